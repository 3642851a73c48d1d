# The paper's case study (Table 1): one scripted upstream vehicle and a CACC platoon of four CAVs.
#
# The paper gives the seven traffic states but not their periods. This is our reconstruction
# (issue #2), not the paper's: 0-20 s 15 m/s; 20-40 s +0.5 m/s2 to 25; 40-80 s 25; 80-100 s
# -0.5 m/s2 to 15; 100-130 s 15; 130-140 s +0.5 m/s2 to 20; 140-200 s 20.
# The paper's s^0 for IADM is not given: we use Table 2's 2.0 m. The ideal link (no loss, fixed
# 100 ms) is the channel default. The follower feeds the received (100 ms old) state to IADM as the
# paper writes it (v2x.extrapolation: none); constant_speed, a delay compensator the paper does not
# describe, is a switch (--set vehicles.*.v2x.extrapolation=constant_speed). See docs/model.md for
# every reading.
name: paper-platoon
description: >-
  Paper Table 1: scripted upstream vehicle at 80 m, IADM platoon at 60/40/20/0 m, all at 15 m/s,
  ideal V2X link with the paper's fixed 100 ms delay, 200 s at 0.1 s.
seed: 0
step_s: 0.1
duration_s: 200
vehicles:
  - id: lead
    role: scripted
    connected: true
    length_m: 5.0
    initial_position_m: 80
    initial_speed_mps: 15
    controller:
      model: scripted
      profile:
        - {start_s: 20, target_mps: 25, accel_mps2: 0.5}
        - {start_s: 80, target_mps: 15, accel_mps2: 0.5}
        - {start_s: 130, target_mps: 20, accel_mps2: 0.5}
  - &cav
    id: cav1
    role: cav
    connected: true
    length_m: 5.0
    initial_position_m: 60
    initial_speed_mps: 15
    controller: {model: iadm, max_accel_mps2: 1.5, max_decel_mps2: 1.5, free_flow_speed_mps: 25}
    sensor: {range_m: 150}
    v2x: {range_m: 300, timeout_s: 0.5, extrapolation: none}
    fusion: {policy: v2x_first}
  - {<<: *cav, id: cav2, initial_position_m: 40}
  - {<<: *cav, id: cav3, initial_position_m: 20}
  - {<<: *cav, id: cav4, initial_position_m: 0}
metrics:
  platoon: [cav1, cav2, cav3, cav4]
  reference: cav1
  jerk_from_s: 20
  gap_error: reference
