# Static equilibrium (paper eqs. 18-22): the upstream vehicle brakes to a standstill; the CAV behind
# it must come to rest one standstill gap s^0 short of it and never collide.
name: stop
description: >-
  A scripted vehicle brakes from 15 m/s to a standstill at 1 m/s2 from 10 s; one IADM CAV follows.
seed: 0
step_s: 0.1
duration_s: 60
vehicles:
  - id: lead
    role: scripted
    connected: true
    length_m: 5.0
    initial_position_m: 40
    initial_speed_mps: 15
    controller:
      model: scripted
      profile:
        - {start_s: 10, target_mps: 0, accel_mps2: 1.0}
  - id: cav1
    role: cav
    connected: true
    length_m: 5.0
    initial_position_m: 0
    initial_speed_mps: 15
    controller: {model: iadm, max_accel_mps2: 1.5, max_decel_mps2: 1.5, free_flow_speed_mps: 25}
    sensor: {range_m: 150}
    v2x: {range_m: 300, extrapolation: none}  # as the paper writes it (docs/model.md)
metrics:
  platoon: [cav1]
  jerk_from_s: 0
