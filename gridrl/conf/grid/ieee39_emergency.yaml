# ieee39's emergency family: the IEEE 39-bus grid of ieee39.yaml at 115-120 % load, where about half the bipole
# blocks cannot be covered within the limits by re-dispatch alone, with the receiving area's seven load buses
# sheddable (up to 10 % of their demand). Training: recipes/train.py +emergency=ieee39.
name: ieee39_emergency
case: case39.m
source: MATPOWER case39.m (see gridrl/grid/data/ATTRIBUTION.md)
frequency_hz: 60.0
areas: case
droop_pu: 0.05
load_damping: 1.0
hvdc_displaces: area
hvdc:
  - {name: hvdc_bus8, bus: 8, p_mw: 940.0, poles: 2}
monitored:
  ties: all
  flowgates:
    - {name: into_area_1, into_area: 1}
limits: {rule: nominal_plus_margin, margin_mw: 120.0}
plants: per_bus
controllable_loads: {buses: [4, 7, 8, 9, 12, 31, 39], max_shed_fraction: 0.1}
scenario:
  load_scale: [1.15, 1.2]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
