# ACTIVSg2000 synthetic Texas grid (MATPOWER case_ACTIVSg2000.m), 8 areas from the case's area column.
# Area 5 (North Central, the Dallas-Fort Worth region: 22.3 GW of load, a natural importer of about
# 9.5 GW) receives two two-pole HVDC infeeds of 3000 MW each (6000 MW: 8.9% of the system load of
# 67.1 GW, 27% of area 5's load) at the 500 kV buses 5033 (Dallas 1) and 5063 (Arlington 1); their MW
# displace area-5 generation in the base case. The flowgate "into_area_5" is the signed sum of the
# tie-line flows into area 5. Limits: nominal-case flow + 500 MW (one rule for every element).
name: activsg2000
case: case_ACTIVSg2000.m
source: MATPOWER 8.1 case_ACTIVSg2000.m (Birchfield et al. 2017), CC-BY-4.0 (see gridrl/grid/data/ATTRIBUTION.md)
frequency_hz: 60.0
areas: case
droop_pu: 0.05
load_damping: 1.0
hvdc_displaces: area
hvdc:
  - {name: hvdc_bus5033, bus: 5033, p_mw: 3000.0, poles: 2}
  - {name: hvdc_bus5063, bus: 5063, p_mw: 3000.0, poles: 2}
monitored:
  ties: all
  flowgates:
    - {name: into_area_5, into_area: 5}
limits: {rule: nominal_plus_margin, margin_mw: 500.0}
plants: per_bus
controllable_loads: {buses: none, max_shed_fraction: 0.1}
scenario:
  load_scale: [0.9, 1.1]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
