# The paper's stability study (Figs. 8-10): the case study of Table 1 plus a disturbance.
#
# The paper gives the seven traffic states but not their periods. This is our reconstruction
# (issue #2), not the paper's: 0-20 s 15 m/s; 20-40 s +0.5 m/s2 to 25; 40-80 s 25; 80-100 s
# -0.5 m/s2 to 15; 100-130 s 15; 130-140 s +0.5 m/s2 to 20; 140-200 s 20.
# The paper's s^0 for IADM is not given: we use Table 2's 2.0 m. The ideal link (no loss, fixed
# 100 ms) is the channel default. The follower feeds the received (100 ms old) state to IADM as the
# paper writes it (v2x.extrapolation: none); constant_speed, a delay compensator the paper does not
# describe, is a switch (--set vehicles.*.v2x.extrapolation=constant_speed). See docs/model.md for
# every reading.
name: paper-perturbation
description: >-
  paper-platoon plus a disturbance for local and string stability: at 150 s the upstream vehicle
  drops from 20 to 15 m/s over 2 s and recovers to 20 over the next 2 s.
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
        # the disturbance: 20 -> 15 m/s over 2 s, back to 20 over the next 2 s
        - {start_s: 150, target_mps: 15, accel_mps2: 2.5}
        - {start_s: 152, target_mps: 20, accel_mps2: 2.5}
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
  stability_window_s: [150, 200]
