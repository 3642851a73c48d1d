# Misbehaviour detection on and off against attackers (issue 17, items 3-4; docs/misbehaviour.md,
# docs/security.md "Attacks").
#
# cav1 (an insider: its beacons are validly signed) attacks from t = 30 s; every CAV runs the
# detector or none. The attacks (VeReMi's, and a Sybil):
#   offset-10   constant position offset -10 m: cav1 claims to be 10 m closer than it is
#   offset+1.5  +1.5 m: farther, within the fusion's association tolerance of 2 m (the follower
#               trusts a gap 1.5 m too large; a larger positive offset is dropped by the fusion
#               already: docs/misbehaviour.md, "What is not detected")
#   speed-5     constant speed 5 m/s (the truth is 15-25 m/s)
#   random-speed  a uniform speed in [0, 30] m/s per beacon
#   stop        eventual stop: its beacons freeze where it was at 30 s, speed 0
#   braking     phantom braking: its beacons report a hard deceleration from its speed at 30 s
#   sybil       two fake vehicles 8 m apart behind cav1 (in the gap its follower keeps)
# To add an attack: one more value (an `attackers` list) with its label. 80 s (the attack runs 50 s
# of it), a channel of PDR 0.9 so the seeds differ. 7 attacks x 2 x 5 controllers x 2 seeds = 140
# runs, in process (the batch engine does not step attackers).
name: attack-detection
description: >-
  Seven attacks of cav1 from t = 30 s (position offsets, false speeds, eventual stop, phantom braking,
  Sybil) x misbehaviour detection {off, on} x IADM / IDM / ACC / CACC on paper-platoon (80 s, PDR 0.9)
  x 2 seeds.
scenario: paper-platoon
set:
  duration_s: 80
  channel.pdr.value: 0.9
grid:
  - name: attack
    path: attackers
    labels: [offset-10, offset+1.5, speed-5, random-speed, stop, braking, sybil]
    values:
      - [{kind: constant_position_offset, vehicle: cav1, offset_m: -10, from_s: 30}]
      - [{kind: constant_position_offset, vehicle: cav1, offset_m: 1.5, from_s: 30}]
      - [{kind: constant_speed, vehicle: cav1, speed_mps: 5, from_s: 30}]
      - [{kind: random_speed, vehicle: cav1, min_mps: 0, max_mps: 30, from_s: 30}]
      - [{kind: eventual_stop, vehicle: cav1, from_s: 30}]
      - [{kind: phantom_braking, vehicle: cav1, from_s: 30}]
      - [{kind: sybil, vehicle: cav1, count: 2, side: behind, spacing_m: 8, from_s: 30}]
  - {name: detection, path: vehicles.*.misbehaviour.enabled, values: [false, true]}
  - {name: controller, path: vehicles.*.controller.model, values: [iadm, idm, acc, cacc, ploeg]}
seeds: 2
report:
  compare: detection
  side_by_side: [collision_rate, min_gap_m, ttc_below_3s_s, speed_error_l1, detection_tpr, detection_fpr,
                 time_to_detect_s]
