# Dynamic data for the time-domain replay of ieee39 decisions (gridrl.verify, ANDES 2.0.0).
#
# The network, loads and dispatch come from our own grid (case39.m + gridrl/conf/grid/ieee39.yaml) and the
# snapshot; only the machines and their controls come from ANDES's bundled ieee39_full.xlsx: 10 GENROU
# machines, TGOV1N governors, IEEEX1 exciters, IEEEST stabilisers (mode 3, electrical power input).
# Every assumption of our steady-state power flow is carried into the time domain here, not in code, so
# that the settled state of a replay is the power flow's solution:
#   - droop: R_i = droop_pu (grid overlay, 0.05) * Sn_i / Pmax_i on the machine base Sn_i, so that the
#     governor's stiffness is Pmax_i / (R f0) MW/Hz as in the power flow's distributed slack (the stock
#     R = 0.05 on Sn gives 3646 MW/Hz instead of our 2560);
#   - loads: every load constant power (voltage exponent 0) with frequency exponent bp_j = D P_case,j / P_j
#     (D = load_damping of the grid overlay, 1.0), i.e. D P_case,j / f0 MW/Hz as the power flow's load damping
#     (ANDES FLoad; a plain PQ load turns into a constant impedance in the time domain);
#   - no stator resistance (GENROU ra = 0: the power flow has no machine losses), no machine or turbine
#     damping (D = 0, Dt = 0: primary response is the governors' and the loads' only);
#   - governor valve limits that never bind (VMAX = 2 Pmax / Sn, VMIN = 0): the power flow's primary response
#     has no limit.
name: ieee39
grid: ieee39
source: ANDES 2.0.0 bundled case ieee39/ieee39_full.xlsx (dynamic sheets only)
dynamic_case: ieee39/ieee39_full.xlsx   # an ANDES bundled case (andes.get_case), or a path relative to this file
machines: GENROU                        # one machine per unit, matched to our units by bus number
governors: TGOV1N                       # the model whose paux0 receives the re-dispatch (MW / base MVA)
models: [GENROU, TGOV1N, IEEEX1, IEEEST] # the sheets copied from the dynamic case (their links by idx kept)
overrides:                              # set on every device of the model, after the sheet's values
  GENROU: {ra: 0.0, D: 0.0}
  TGOV1N: {Dt: 0.0, VMIN: 0.0}
governor:
  droop: grid                           # R_i = droop_pu * Sn_i / Pmax_i (the grid overlay's droop_pu)
  valve_max_over_pmax: 2.0              # VMAX_i = 2 Pmax_i / Sn_i
loads:
  voltage_exponent: 0.0                 # constant power, P and Q
  damping: grid                         # bp_j = load_damping * P_case,j / P_j
bus_frequency: {tf_s: 0.02, tw_s: 0.02} # ANDES BusFreq filter and washout at every bus (the sheet's values)
event:
  t_block_s: 1.0                        # the HVDC block (its infeed an FLoad of negative power, altered at once)
  # decision computation (~20 ms, validated ensemble p99 on ieee39 ~2 ms + oracle fallback) + telecontrol to the
  # plants (~0.2-0.3 s) + the plants' own controller: the new setpoints start 0.5 s after the block
  decision_delay_s: 0.5
  # the setpoint change is ramped linearly over ramp_s (steps of ramp_step_s): a plant's load controller moves its
  # reference at a rate, not by hundreds of MW at once; with a step (ramp_s: 0) the stock IEEEST stabilisers
  # (electrical-power input) drive 14 of 36 ensemble decisions to voltage collapse (docs/results/ieee39/time_domain)
  ramp_s: 2.0
  ramp_step_s: 0.1
simulation:
  t_end_s: 25.0                         # settled values within 0.04 mHz of those at 30 s (measured on 4 replays, test rows 1-2)
  step_s: 0.0333333333                  # ANDES's fixed trapezoidal step (1/30 s)
settle:
  window_s: 2.0                         # settled values: the mean over the last window_s of the run
  max_drift_hz: 0.0005                  # |COI delta f change over that window| above this: not settled
