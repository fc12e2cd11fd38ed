# ieee118's emergency family: the IEEE 118-bus grid of ieee118.yaml with the receiving area's reserves cut (its
# largest unit, generator row 29 at bus 66, 784 MW, out of service, and the infeed displacing generation
# system-wide instead of in area 2), so that about half the bipole and monopole blocks cannot be covered within
# the flowgate's limit by re-dispatch alone; area 2's eight largest load buses are sheddable up to 25 % of their
# demand. Training: recipes/train.py +emergency=ieee118.
name: ieee118_emergency
case: pglib_opf_case118_ieee.m
source: IEEE PES PGLib-OPF v23.07 pglib_opf_case118_ieee.m, CC-BY-4.0 (see gridrl/grid/data/ATTRIBUTION.md)
frequency_hz: 60.0
areas:
  1: [1-23, 25-32, 113-115, 117]
  2: [33-67]
  3: [24, 68-112, 116, 118]
droop_pu: 0.05
load_damping: 1.0
hvdc_displaces: system
hvdc:
  - {name: hvdc_bus64, bus: 64, p_mw: 640.0, poles: 2}
monitored:
  ties: all
  flowgates:
    - {name: into_area_2, into_area: 2}
limits: {rule: nominal_plus_margin, margin_mw: 100.0}
plants: per_bus
out_of_service: {gens: [29]}
controllable_loads: {buses: [59, 54, 42, 49, 56, 60, 62, 40], max_shed_fraction: 0.25}
scenario:
  load_scale: [0.9, 1.1]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
