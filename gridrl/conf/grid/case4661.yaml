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
# HVDC. The two grouped areas that import the most in the nominal case receive one two-pole infeed each, at their
# 500 kV bus with the most load within two branches: 3000 MW at bus 4339 into area 1 (15 % of its load) and 2000 MW
# at bus 3891 into area 5 (11 %); 5.7 % of the system load together. Their MW displace generation of the receiving
# area in the nominal case. The benchmark covers a block by every unit in proportion to its up-reserve, so most of
# the lost power comes over the ties (area 1 holds 14 % of the system's up-reserve, area 5 24 %).
#
# Monitored: the 47 tie-lines (branches between two groups) with the largest flow in the nominal case, 72-797 MW (20
# at 500 kV, 20 at 345 kV, 7 at 138 kV), and the flowgates into the two receiving areas: 49 elements. Limits: the
# nominal-case flow + 500 MW, one rule for every element (500 MW: load scaled by U(0.9, 1.1) per load moves the
# flowgate into area 1 by up to 425 MW over 1000 draws, std 124 MW, so that no pre-disturbance state overflows).
#
# Dispatch. The case's PG column is not a power-flow solution: PGLib replaced the SDET setpoints (listed in the
# file's "Generator Setpoint Replacement Notes") by values that add up to 98.5 GW for 88.2 GW of load, and their
# re-scaling to the demand puts 70-93 degrees (DC estimate) across the branches 1694-1804, 3003-3761 and 4073-4105:
# the power flow diverges (lightsim2grid and PYPOWER alike). gen_p_mw below gives the SDET setpoints of those notes
# (the file stays byte for byte PGLib's); with them the nominal state converges (5 Newton iterations, 1317 MW of
# losses). tests/test_grid_case4661.py checks the list against the notes.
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
gen_p_mw: [  # MW per generator row (0: out of service): the SDET setpoints of the case file's notes
  1.91, 66.26, 11.04, 186.65, 54.68, 110, 0, 110, 0, 180, 200, 0, 160, 400.07, 231.27, 0,
  0, 47, 55, 15, 17.41, 0, 0, 20, 0, 0, 180, 0, 45, 0, 0, 0,
  0, 52.1, 3.2, 0, 0, 0, 16, 10, 10, 0, 0, 13.2, 3.8, 0, 0, 0,
  0.3, 0, 0, 32, 23, 9.6, 0, 15.04, 26.7, 16.5, 285.4, 331.61, 216, 228, 228, 228,
  300.63, 308.82, 308.82, 289.31, 289.28, 289.32, 289.31, 294.28, 294.28, 294.28, 291.91, 291.91, 292.03, 670.07, 697.51, 244.05,
  0, 0, 0, 0, 1638.98, 0, 0, 0, 403.63, 290.98, 252.68, 0, 0, 202.5, 202.5, 202.5,
  294.4, 299.39, 7.42, 5.68, 37.5, 37.5, 49.44, 34.5, 34.5, 55.5, 15, 15, 15, 70.22, 27.08, 0,
  14.81, 57.55, 3.29, 0, 78.14, 0, 37.5, 22.5, 32.32, 0, 29.67, 15.64, 35, 69, 214.98, 9.99,
  106.4, 51.16, 205, 0, 0, 205, 225, 185, 330.68, 330, 99.41, 91.13, 0, 0, 0, 0,
  9.85, 0, 12.73, 0, 0, 0, 0, 0, 55, 15, 0, 0, 52, 0, 0, 58,
  205, 0, 0, 0, 0, 34.97, 0, 19.66, 0, 0, 0, 0, 0, 0, 0, 129,
  57.6, 155.52, 215.02, 215, 205, 0, 0, 0, 0, 0, 0, 0, 0, 0, 215, 3.1,
  125, 110, 0, 59.78, 0, 0, 119.37, 119.37, 119.37, 0, 0, 0.4, 0.3, 49, 0.2, 0.3,
  1, 8, 4.5, 4.8, 0, 0, 0.85, 0, 0.2, 0.3, 0.5, 1.1, 0.9, 0.1, 17.6, 0.2,
  4, 4, 0, 0, 0, 255.16, 340.23, 337.64, 0, 0, 225, 205, 0, 370, 370, 0,
  0, 0, 0, 0, 180, 0, 0, 0, 345, 106.57, 110, 0, 110, 0, 0, 200,
  40.33, 180, 200, 0, 160, 400.11, 252.36, 0, 213.45, 0, 3.61, 47, 55, 15, 0, 0,
  110, 50, 0, 0, 0, 37.4, 0, 0, 50, 40, 0, 20, 2.88, 0, 180, 0,
  0, 22.71, 2.22, 2.5, 2.5, 25.87, 0, 45, 0, 0, 0, 0, 0.2, 0, 0.2, 0,
  0, 0, 0, 3.2, 0, 0, 0, 16, 10, 10, 0, 0, 0, 0, 13.2, 3.8,
  0, 0, 0, 0.8, 0, 0, 0.3, 0.49, 0, 0, 0, 32, 23, 3.4, 0, 4.76,
  9.6, 0, 26.7, 16.5, 21.6, 0, 0, 0, 2.7, 0, 0, 287.23, 287.16, 800.59, 0, 0,
  0, 0, 0, 143.51, 589.61, 220.08, 220.08, 220.08, 220.08, 247.3, 247.3, 232.05, 232.03, 105.75, 78.75, 190.58,
  190.58, 190.58, 190.58, 165, 165, 165, 165, 140.4, 53.32, 53.37, 68.04, 35.64, 41.04, 67.5, 115.92, 115.92,
  115.92, 34.56, 0, 31.49, 180, 49.5, 12.96, 39.96, 39.96, 20.25, 54.64, 0, 24, 24, 31.32, 37.5,
  37.5, 24.75, 158.84, 158.79, 40.01, 14.04, 12.45, 176.01, 175.94, 175.5, 175.49, 175.52, 25.2, 60, 60, 60,
  48.75, 18, 31.85, 8.89, 0, 0, 0, 19.56, 57.71, 20.43, 7.5, 9.3, 9.3, 0, 0, 37.5,
  0, 50.09, 0, 2.55, 29.36, 16.15, 0, 66, 180, 0, 0, 345, 370, 320, 503.4, 503.4,
  503.4, 370, 340, 340, 205, 0, 0, 205, 225, 185, 330, 330, 210, 225, 195, 0,
  0, 225, 215, 220, 210, 0, 225, 205, 132.52, 0.42, 0, 0, 19, 215, 0, 115,
  115, 0, 29.08, 0, 115, 105, 225, 205, 0, 0, 0, 0, 0, 224, 350, 0,
  0, 2.5, 0, 93, 12, 0, 0, 0, 1.79, 205, 0, 0, 0, 0, 0, 0,
  0, 0, 8.5, 0.3, 0, 0, 0, 190, 0, 0, 6.07, 0, 0, 6.1, 0, 0,
  5, 0, 60, 0, 0, 0, 110, 110, 0, 0, 0, 0, 31, 13, 0, 0,
  8.69, 0, 0, 0, 0, 16.06, 0, 15, 3.88, 0, 0, 0, 0, 0, 0, 0,
  0, 25, 15, 17, 17, 17, 0, 0, 0, 0, 0, 0, 0, 0, 17.64, 0,
  43, 0, 0, 16.62, 11.56, 14, 13.5, 13.5, 3.8, 4.2, 0, 100, 0, 0, 0, 110,
  0, 13.19, 0, 0, 0, 0, 0, 57.6, 180, 180, 0, 0, 345, 370, 320, 429.02,
  429.02, 429.02, 370, 340, 340, 205, 0, 0, 205, 225, 185, 330, 330, 0, 0, 17.52,
  225, 215, 0, 0, 220, 210, 0, 225, 205, 383, 357, 91.8, 0, 0, 19, 115,
  115, 0, 0, 115, 205, 225, 205, 110, 0, 110, 0, 0, 0, 180, 200, 0,
  200, 261, 189, 0, 235, 220, 220, 206, 194, 180, 200, 0, 160, 400, 0, 0,
  0, 1.5, 1.6, 0, 0, 350, 9.16, 0.9, 0.55, 0.55, 0, 20, 0, 0, 20, 0,
  0, 0, 0, 30, 2, 38, 47, 47, 15, 55, 15, 0, 0, 0.3, 31.15, 0,
  0, 1, 0, 0, 38.43, 1, 0, 0, 0, 11.61, 0, 0, 25, 15, 0, 90,
  70, 0, 100, 0, 0, 0, 110, 18.51, 1.5, 4.44, 50, 0, 0, 0, 2.44, 2.7,
  1.9, 4, 0, 1.1, 3, 2, 0, 2.5, 48.3, 50, 40, 0, 20, 3.9, 14.71, 116.53,
  42.84, 2.5, 1.9, 0.7, 3, 0, 2, 0, 180, 1.63, 0.3, 2.7, 1, 0, 2.22, 0,
  2.5, 2.5, 2.52, 225, 0, 0, 33.24, 30.35, 1, 0, 0, 45, 0, 0, 0, 0.4,
  0, 0, 49, 0, 9.25, 0, 0, 3.2, 0, 0, 0, 16, 10, 10, 0, 0,
  0, 0, 0, 13.2, 3.8, 0, 0, 0.3, 5, 0, 0, 0.5, 0.8, 4.39, 0, 0,
  0, 3.18, 0.3, 0.49, 0, 0, 32, 23, 3.4, 9.6, 0, 26.7, 16.5, 21.6, 0, 0,
  0, 0, 0, 4, 0, 0, 0, 0, 0, 0, 0, 233.56, 0, 57.6, 0, 18.81,
  215, 115.5, 115, 115, 0, 43, 43, 110, 0, 0, 0, 0, 0, 90, 70, 120,
  0, 2.46, 5.89, 9.47, 0, 0, 2.55, 47.34, 0, 0, 0, 119.31, 119.31, 119.31, 0, 49,
  0, 0.3, 4.8, 4.8, 0.2, 0, 1.1, 0.3, 0.9, 0.1, 4, 0.2, 288.18, 288.18, 288.18, 288.55,
  288.55, 288.58, 287.23, 287.26, 230.25, 230.25, 230.25, 230.25, 230.25, 230.25, 230.25, 230.25, 280, 280.05, 0, 234.52,
  0, 0, 0, 18.05, 180.02, 0, 0, 15, 0, 5.2, 5, 1.68, 1.68, 9.64, 2.79, 0.56,
  12.97, 0, 0, 107.32, 180, 0, 0, 15, 0, 1, 180, 0, 0, 0, 180.16, 200,
  191.16, 3.63, 150, 0, 1.71, 0.22, 1.13, 6, 0, 50, 9, 9, 1.69, 0, 0, 0,
  0, 210, 210.11, 210.11, 0, 0, 225, 215, 0, 8.87, 0, 0, 0, 0, 0, 0,
  8.5, 0.3, 0, 190, 0, 0, 6.1, 5, 0, 60, 0, 0, 31, 13, 0, 0,
  0, 43, 14, 13.5, 13.5, 3.8, 4.2, 0, 0, 0, 28.65, 49.68, 49.68, 34.5, 34.5, 7.49,
  16.21, 75.04, 10.84, 0, 0, 0, 0, 15.82, 0, 14.88, 192.98, 474.38, 205, 0, 0, 205,
  225, 185, 330, 330, 0, 225, 215, 0, 16.13, 55, 15, 0, 0, 205, 0, 0,
  0, 0, 0, 0, 0, 0, 6.57, 57.6, 290.2, 290.2, 144, 286.84, 286.84, 286.84, 286.84, 286.84,
  0, 111.65, 288.55, 288.55, 288.58, 289.22, 288.64, 0, 288.17, 288.45, 289.95, 290.75, 291.18, 290, 270, 135,
  292.39, 292.37, 292.76, 292.78, 300.42, 300.4, 300.45, 300.45, 298.57, 298.6, 299.91, 300.36, 300.9, 300.22, 299.9, 299.91,
  293.32, 293.31, 293.39, 293.9, 291.47, 291.47, 291.47, 291.47, 290.96, 290.96, 290.96, 304.96, 304.96, 105, 105, 105,
  0, 449.22, 572.03, 878.3, 0, 0, 0, 0, 0, 445.7, 0, 0, 0, 0, 0, 0,
  0, 0, 0, 0, 0, 0, 0, 0, 0, 168.84, 154.96, 61.5, 61.5, 61.5, 61.5, 96,
  0, 220, 210, 0, 174.8, 174.8, 0, 0, 0, 8.23, 0, 0, 19, 12.81, 0, 115,
  105, 0, 0, 0, 0, 0, 4.27, 0, 0, 17, 17, 17, 0, 0, 6.76, 29.89,
  0, 100, 0, 0, 0, 0, 0, 224.88
]
load_damping: 1.0
hvdc_displaces: area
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
