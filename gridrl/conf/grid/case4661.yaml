# PGLib-OPF pglib_opf_case4661_sdet.m (4661 buses, 5997 branches, 1176 generators of which 724 in service, 22 case
# areas, 88.2 GW of load; PNNL's SDET tool, public domain, see gridrl/grid/data/ATTRIBUTION.md), grouped into five
# control areas with two HVDC infeeds: the paper's problem (five provinces, two blocked HVDC lines, 49 monitored
# tie-lines and flowgates).
#
# Areas. The case has no bus coordinates, so the grouping follows the connectivity of the area graph (case areas as
# nodes, the summed rateA of the in-service branches between two case areas as edge weights). Seeds: the five case
# areas with the most load (21, 12, 2, 11, 10). Then, until every case area is placed, the group with the least load
# that touches an unplaced case area takes the unplaced case area with the largest summed rateA to it. Result (case
# areas, load):
#   area 1: 21                              20.0 GW, imports 2.5 GW in the nominal case
#   area 2: 1, 8, 12, 17                    18.5 GW, exports 1.0 GW
#   area 3: 2, 15                           13.2 GW, exports 2.2 GW
#   area 4: 4, 9, 11, 16, 20, 22            19.0 GW, imports 0.1 GW
#   area 5: 3, 5, 6, 7, 10, 13, 14, 18, 19  17.5 GW, imports 0.6 GW
# Each group is connected and holds up- and down-reserve in the nominal case (the least: 6.7 GW up in area 3,
# 6.6 GW down in area 4). The bus lists below are the case areas' bus-number ranges (buses 536, 2889 and
# 3251 do not exist). 163 in-service branches join two groups.
#
# HVDC. The two grouped areas that import the most in the SDET nominal case (below) receive one two-pole infeed each,
# at their 500 kV bus with the most load within two branches: 3000 MW at bus 4339 into area 1 (15 % of its load) and
# 2000 MW at bus 3891 into area 5 (11 %); 5.7 % of the system load together. The benchmark covers a block by every
# unit in proportion to its up-reserve, so most of the lost power comes over the ties.
#
# Monitored: the 47 tie-lines (branches between two groups) with the largest flow in the SDET nominal case, 72-797 MW
# (20 at 500 kV, 20 at 345 kV, 7 at 138 kV), and the flowgates into the two receiving areas: 49 elements. Limits: the
# nominal-case flow + 500 MW, one rule for every element (load scaled by U(0.9, 1.1) per load moves no monitored flow
# by more than 500 MW, so that no pre-disturbance state overflows).
#
# Dispatch. The case's PG column is not a power-flow solution: PGLib replaced the SDET setpoints (listed in the
# file's "Generator Setpoint Replacement Notes") by values that add up to 98.5 GW for 88.2 GW of load, and their re-
# scaling to the demand puts 70-93 degrees (DC estimate) across the branches 1694-1804, 3003-3761 and 4073-4105: the
# power flow diverges (lightsim2grid and PYPOWER alike). With the SDET setpoints of the notes, the infeeds
# displacing the receiving area's generation, the nominal state converges with 1317 MW of losses, and a re-dispatch
# that minimises losses lowers them by about 40 % wherever it starts: a system-wide re-dispatch, not the block's
# cover the paper measures. gen_p_mw below is therefore the loss-minimal dispatch of that nominal state (gridrl's AC
# optimum with the frequency band closed, every unit within its limits, the monitored elements within their SDET
# nominal flow + 500 MW, 0.01 MW steps), which carries the infeeds (hvdc_displaces: none): 786 MW of losses. The
# file stays byte for byte PGLib's; docs/experiments/2026-12-22-case4661-dispatch.md derives the list,
# tests/test_grid_case4661.py checks the SDET start against the notes and the list against a new solve (slow).
name: case4661
case: pglib_opf_case4661_sdet.m
source: PGLib-OPF v23.07 pglib_opf_case4661_sdet.m, public domain (PNNL SDET), see gridrl/grid/data/ATTRIBUTION.md
frequency_hz: 60.0
areas:
  1: [4203-4554]
  2: [1-168, 805-901, 2593-2888, 2890-3250, 3252-3515, 3821-3881]
  3: [169-310, 3674-3747]
  4: [402-470, 902-1207, 1932-2592, 3748-3820, 4111-4202, 4555-4664]
  5: [311-401, 471-535, 537-804, 1208-1931, 3516-3673, 3882-4110]
droop_pu: 0.05
gen_p_mw: [  # MW per generator row (0: out of service): the loss-minimal dispatch (see Dispatch above)
  1.59, 170.7, 46.11, 155.54, 45.57, 91.67, 0, 91.67, 0, 150, 150, 0, 133.34, 186, 442.98, 0,
  0, 55, 55.49, 62.21, 36.54, 0, 0, 16.68, 0, 0, 150, 0, 55, 0, 0, 0,
  0, 71.88, 84.73, 0, 0, 0, 20, 20, 20, 0, 0, 8.15, 103.83, 0, 0, 0,
  81.08, 0, 0, 40, 40, 35, 0, 44.72, 33.38, 27, 27.51, 304.31, 0.35, 181.75, 236.4, 181.69,
  308.6, 432.35, 432.35, 113.81, 110.79, 115.36, 113.8, 283.49, 283.49, 283.49, 131.25, 131.25, 142.94, 558.4, 624.07, 917.82,
  0, 0, 0, 0, 1966.77, 0, 0, 0, 428.51, 363.72, 287.55, 0, 0, 28.65, 28.65, 28.65,
  201.3, 419.15, 32.9, 43.57, 46.88, 46.88, 41.2, 24.49, 21.16, 28.73, 6.35, 6.35, 6.35, 15.42, 18.77, 0,
  34.71, 76.89, 43.63, 0, 93.14, 0, 46.88, 13.06, 47.76, 0, 44.67, 13.03, 55.13, 78.29, 56.15, 27.17,
  88.67, 42.63, 110, 0, 0, 110, 110, 120, 275.25, 250.02, 147.16, 75.94, 0, 0, 0, 0,
  8.2, 0, 37.61, 0, 0, 0, 0, 0, 47.72, 50.66, 0, 0, 37, 0, 0, 50,
  135, 0, 0, 0, 0, 40.03, 0, 48.18, 0, 0, 0, 0, 0, 0, 0, 108,
  112, 194.4, 120.02, 196.28, 135, 0, 0, 0, 0, 0, 0, 0, 0, 0, 120, 12.04,
  70, 70, 257, 121.92, 0, 0, 43.91, 43.91, 43.91, -199.99, 0, 34.16, 14.64, 55, 118.74, 5.53,
  0.74, 19.17, 0.79, 22, 0, 0, 48.72, 0, 24.89, 17.2, 12.54, 22.2, 6.94, 26.13, 4.6, 11.92,
  6.59, 0.02, 0, 0, 0, 375.27, 331.61, 329.41, 0, 0, 135, 135, 0, 242.97, 188.01, 41.92,
  39.53, 0, 0, 0, 140, 0, 0, 0, 240, 88.81, 91.67, 0, 91.67, 0, 0, 250,
  73.62, 150, 150, 0, 133.34, 333.43, 796.08, 0, 311.93, 0, 28.86, 55, 62.29, 70.27, 0, 0,
  91.67, 62.5, 0, 0, 0, 31.16, 0, 0, 40, 35, 0, 16.68, 36.7, 0, 150, 0,
  0, 66.5, 2, 19.67, 36.91, 55.01, 0, 55, 0, 0, 0, 0, 65.51, 0, 59.45, 0,
  0, 0, 0, 94.88, 0, 0, 0, 20, 20, 20, 0, 0, 0, 0, 8.07, 91.84,
  0, 0, 0, 0, 0, 0, 253, 68.89, 0, 0, 0, 40, 40, 18, 0, 39.07,
  35, 0, 33.38, 27, 27, 0, 0, 0, 33.13, 0, 0, 402.12, 402.16, 979.15, 0, 0,
  0, 0, 0, 119.59, 550.59, 235.23, 235.23, 237.9, 237.9, 346.23, 346.23, 324.87, 324.85, 56.66, 68.34, 266.82,
  266.82, 266.82, 266.81, 74.64, 74.63, 78.22, 78.22, 42.12, 24.91, 24.91, 8.37, 18.56, 13.4, 15.31, 63.94, 63.94,
  63.94, 24.56, 0, 46.49, 111.53, 61.87, 3.13, 21.51, 21.51, 11.74, 4.89, 0, 4.62, 6.82, 4.88, 46.88,
  29.12, 2.9, 0.17, 0.15, 33.35, 1.1, 15.56, 170.24, 148.89, 33.77, 33.07, 35.04, 1.58, 19.78, 19.78, 19.36,
  15.82, 10.61, 26.54, 7.41, 0, 0, 0, 16.3, 60.98, 17.03, 0.88, 1.55, 1.55, 0, 0, 29.12,
  0, 79.12, 0, 28.67, 24.47, 13.46, 0, 28.3, 110, 0, 0, 240, 240, 240, 419.5, 419.5,
  419.5, 240, 240, 240, 110, 0, 0, 110, 110, 120, 255, 250, 129, 129, 129, 0,
  0, 154.36, 153.84, 140, 140, 0, 140, 140, 110.43, 0.35, 0, 0, 23.75, 120, 0, 70,
  70, 0, 44.73, 0, 118.46, 131.25, 135, 135, 0, 0, 0, 0, 0, 113, 240, 0,
  0, 41.66, 0, 39.04, 15.97, 0, 0, 0, 25.11, 181.54, 0, 0, 0, 0, 0, 0,
  0, 0, 7.2, 84.49, 0, 0, 0, 129, 0, 0, 31.1, 0, 0, 12, 0, 0,
  35.6, 0, 43.26, 0, 0, 0, 92, 122.45, 0, 0, 0, 0, 38.75, 31, 0, 0,
  28.77, 0, 0, 0, 0, 44.56, 0, 20, 42.79, 0, 0, 0, 0, 0, 0, 0,
  0, 26.06, 20.56, 25, 25, 25, 0, 0, 0, 0, 0, 0, 0, 0, 54.75, 0,
  53.75, 0, 0, 37.53, 9.64, 6.26, 6.18, 6.18, 6.69, 6.71, 0, 55, 0, 0, 0, 137.5,
  0, 28.61, 0, 0, 298, 0, 60.92, 112, 221, 200, 0, 0, 240, 240, 240, 285.12,
  285.12, 285.12, 240, 240, 240, 110, 0, 0, 110, 110, 120, 419.33, 250.07, 0, 0, 14.6,
  129, 129, 0, 0, 140, 140, 0, 140, 140, 180, 180, 76.5, 0, 0, 23.75, 70,
  70, 0, 0, 70, 135, 135, 135, 91.67, 0, 91.67, 0, 0, 0, 100, 90.08, 0,
  112.06, 104, 94, 0, 94, 104, 104, 120, 120, 150, 150, 0, 133.34, 186, 0, 0,
  0, 4.34, 7.17, 0, 0, 240, 0, 4.36, 4.36, 4.36, 0, 30, 0, 0, 55, 0,
  0, 0, 0, 59.71, 64.35, 52, 55, 50.26, 50.22, 59.3, 66.88, 0, 0, 0, 54.82, 0,
  0, 92.01, 0, 0, 32.03, 43.59, 0, 0, 0, 42.79, 0, 0, 29.58, 23.39, 0, 70,
  58.33, 0, 101.39, 0, 0, 0, 91.67, 39.42, 16.14, 33.82, 62.5, 0, 0, 0, 20.25, 56.21,
  1.58, 30, 0, 23.21, 19.28, 19.93, 0, 62.17, 91.66, 40, 35, 0, 16.68, 19, 17.65, 136.06,
  63.61, 60.29, 22.24, 24.51, 62.69, 0, 1.67, 0, 150, 137.07, 83.62, 30.86, 60.37, 0, 2, 0,
  38.8, 41.61, 17.38, 94, 0, 0, 88.04, 46.41, 63.44, 0, 0, 55, 0, 0, 0, 0,
  0, 0, 26, 0, 28.96, 0, 0, 126.26, 0, 0, 0, 20, 20, 20, 0, 0,
  0, 0, 0, 8.14, 108.19, 0, 0, 12.08, 20, 0, 0, 0, 268.05, 45.77, 0, 0,
  0, 44.8, 64.74, 48.55, 0, 0, 40, 40, 18, 35, 0, 33.38, 27, 27, 0, 0,
  0, 0, 0, 24, 0, 0, 0, 5.3, 0, 0, 264.64, 303.98, 0, 112, 0, 63.55,
  120, 96.25, 70, 70, 0, 35.83, 52.92, 32.02, 0, 0, 0, 0, 0, 70, 58.33, 79,
  0, 31.96, 4.93, 7.9, 0, 218.11, 104.93, 39.46, 0, 0, 0, 119.34, 119.34, 119.34, 178.99, 55,
  0, 5.56, 0.17, 1.09, 25.04, 0, 19.12, 165.9, 3.18, 38.37, 41.34, 12.11, 264.94, 264.96, 264.87, 344.4,
  344.35, 360.11, 402.12, 402.16, 17.53, 17.53, 17.53, 17.53, 17.6, 17.6, 17.6, 17.6, 275.57, 285.46, 0, 866.3,
  0, 0, 0, 100, 110, 0, 0, 23, 0, 32.57, 8.2, 8.19, 8.21, 12.77, 25.44, 39.47,
  28.32, 0, 0, 194.52, 123.74, 0, 0, 10, 0, 45.09, 135, 0, 0, 0, 100, 90,
  159.31, 31.15, 90, 0, 35.88, 22.4, 23.57, 20, 0, 65, 31, 31, 24.4, 0, 0, 0,
  288, 129, 129, 129, 0, 0, 129, 129, 0, 7.39, 0, 0, 0, 0, 0, 0,
  0, 58.82, 0, 129, 0, 0, 9.77, 9.19, 0, 50.54, 0, 0, 18.88, 15.18, 0, 0,
  0, 53.75, 6.62, 6.52, 6.52, 7.79, 7.78, 0, 0, 0, 28.04, 4.85, 10.82, 15.34, 13.2, 6.24,
  16.09, 62.53, 25.57, 0, 0, 0, 0, 42.77, 0, 29.88, 512.03, 395.31, 110, 0, 0, 110,
  110, 120, 323.23, 250.07, 0, 129, 129, 0, 13.44, 68.75, 77, 0, 0, 172.92, 0, 0,
  0, 0, 0, 0, 0, 0, 20.69, 112, 189.31, 189.31, 180, 104.58, 104.58, 104.58, 104.58, 104.58,
  0, 1356.89, 99.3, 99.28, 103.82, 170.01, 113.54, 0, 205.07, 254.08, 180.93, 407.05, 256.99, 190.37, 33.89, 33.89,
  376.52, 389.35, 395.78, 401.36, 374.72, 359.6, 409.03, 409.3, 418, 418.04, 419.87, 420.5, 421.26, 420.31, 419.87, 419.87,
  85.2, 84.33, 88.87, 137.3, 351.37, 351.33, 351.2, 351.25, 214.25, 214.25, 214.25, 78.08, 78.08, 37.05, 37.05, 37.05,
  0, 516.03, 1199.83, 1053.96, 0, 0, 0, 0, 0, 569.26, 0, 0, 0, 0, 0, 0,
  0, 0, 0, 0, 0, 0, 0, 0, 0, 140.7, 129.13, 56.72, 56.72, 56.72, 56.72, 56.72,
  0, 140, 140, 0, 145.66, 145.66, 0, 0, 0, 6.86, 0, 0, 8.32, 42.22, 0, 70,
  131.25, 0, 0, 0, 0, 0, 36.22, 0, 0, 25, 25, 25, 0, 0, 10.42, 54.75,
  0, 55, 0, 0, 0, 0, 256.34, 255.55
]
load_damping: 1.0
hvdc_displaces: none    # the loss-minimal dispatch above carries the infeeds
hvdc:
  - {name: hvdc_bus4339, bus: 4339, p_mw: 3000.0, poles: 2}
  - {name: hvdc_bus3891, bus: 3891, p_mw: 2000.0, poles: 2}
monitored:
  ties: [
      [3716, 4386], [737, 2664], [206, 4326], [3674, 4221], [1958, 3891], [1213, 4280],
      [804, 4311], [214, 4343], [198, 1219], [3698, 4377], [2738, 3718], [2661, 3607],
      [1208, 4381], [3710, 4315], [513, 3512], [2026, 2710], [173, 4344], [515, 1932],
      [1950, 4098], [197, 2746], [1099, 3218], [1576, 2030], [514, 1935], [2007, 2659],
      [3678, 4214], [2650, 4139], [212, 4324], [1092, 3069], [5, 946], [2692, 4142],
      [2046, 2658], [504, 2683], [223, 1227], [505, 2687], [3441, 3576], [568, 3087],
      [24, 477], [673, 2653], [2024, 3888], [3428, 4661], [10, 4562], [1940, 2739],
      [1415, 2544], [684, 3384], [203, 4340], [489, 1933], [812, 1934]
    ]
  flowgates:
    - {name: into_area_1, into_area: 1}
    - {name: into_area_5, into_area: 5}
limits: {rule: nominal_plus_margin, margin_mw: 500.0}
plants: per_bus
controllable_loads: {buses: none, max_shed_fraction: 0.1}
scenario:
  load_scale: [0.9, 1.1]
  monopole_probability: 0.5
  line_outage_probability: 0.0
  hvdc_scale: 1.0     # the HVDC infeeds' scheduled level before a block, times their p_mw
