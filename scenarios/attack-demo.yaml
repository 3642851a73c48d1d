# An insider attack on the paper's platoon (issue 17 item 3, docs/security.md "Attacks"): paper-platoon
# with cav1 lying from 60 s on (VeReMi's eventual stop): its beacons claim it stopped where it was at
# 60 s, while it truly drives on. cav2 follows the V2X claim (v2x_first) and brakes to a standstill
# behind a phantom; cav3 and cav4 follow cav2. The attack is recorded as ground truth (/attacks).
name: attack-demo
description: >-
  paper-platoon with an insider lie: cav1's beacons claim an eventual stop from 60 s (VeReMi), its
  truth and control unchanged; the followers brake for it.
seed: 0
step_s: 0.1
duration_s: 120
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
attackers:
  - {kind: eventual_stop, vehicle: cav1, from_s: 60}
metrics:
  platoon: [cav1, cav2, cav3, cav4]
  reference: cav1
  jerk_from_s: 20
  gap_error: reference
