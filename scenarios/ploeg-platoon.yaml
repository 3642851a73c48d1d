# paper-platoon (Table 1, our reconstruction of its periods: issue #2) with Ploeg et al. 2011's CACC
# (vehicles/ploeg.py: k_p 0.2, k_d 0.7, h 0.7 s, actuator lag 0.1 s, standstill gap 2 m) over the
# paper's ideal link (fixed 100 ms, no loss). Without a fresh beacon of its predecessor a CAV degrades
# (time gap 1.5 s, the predecessor's acceleration estimated from the sensor; recorded as
# v2x_fallback). See docs/model.md, "Ploeg CACC".
name: ploeg-platoon
description: >-
  paper-platoon with Ploeg's CACC at time gap 0.7 s: scripted upstream vehicle at 80 m, CACC platoon
  at 60/40/20/0 m, all at 15 m/s, ideal V2X link with the paper's fixed 100 ms delay, 200 s at 0.1 s.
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
    controller: {model: ploeg, time_gap_s: 0.7, desired_speed_mps: 25}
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
