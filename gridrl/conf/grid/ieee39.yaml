# IEEE 39-bus New England system (MATPOWER case39.m), 3 areas from the case's area column.
# Area 1 receives a two-pole HVDC infeed of 940 MW (15% of the system load) at bus 8 that
# displaces area-1 generation in the base case; the flowgate "into_area_1" is the signed sum of the
# tie-line flows into area 1. Limits: nominal-case flow + 120 MW (one rule for every element).
name: ieee39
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
controllable_loads: {buses: none, max_shed_fraction: 0.1}
scenario:
  load_scale: [0.9, 1.1]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
