# IEEE 118-bus system (PGLib-OPF pglib_opf_case118_ieee.m), 3 areas by bus ranges (the case has one
# area; the split follows the AEP regions used in multi-area studies, see ATTRIBUTION.md).
# Area 2 (buses 33-67, a natural importer) receives a two-pole HVDC infeed of 640 MW (15% of the
# system load of 4242 MW, 43% of area 2's load) at the 345 kV bus 64 that displaces area-2
# generation in the base case; the flowgate "into_area_2" is the signed sum of the tie-line flows
# into area 2. Limits: nominal-case flow + 100 MW (one rule for every element).
name: ieee118
case: pglib_opf_case118_ieee.m
source: IEEE PES PGLib-OPF v23.07 pglib_opf_case118_ieee.m, CC-BY-4.0 (see gridrl/grid/data/ATTRIBUTION.md)
frequency_hz: 60.0
areas:
  1: [1-23, 25-32, 113-115, 117]
  2: [33-67]
  3: [24, 68-112, 116, 118]
droop_pu: 0.05
load_damping: 1.0
hvdc_displaces: area
hvdc:
  - {name: hvdc_bus64, bus: 64, p_mw: 640.0, poles: 2}
monitored:
  ties: all
  flowgates:
    - {name: into_area_2, into_area: 2}
limits: {rule: nominal_plus_margin, margin_mw: 100.0}
plants: per_bus
controllable_loads: {buses: none, max_shed_fraction: 0.1}
scenario:
  load_scale: [0.9, 1.1]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
