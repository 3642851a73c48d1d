# Misbehaviour detection on and off against attackers (issue 17, item 4; docs/misbehaviour.md).
#
# cav1 (an insider: its beacons are validly signed) runs VeReMi's constant position offset from
# t = 30 s; every CAV runs the detector or none. Offsets: -10 m and -5 m (cav1 claims to be closer
# than it is: its follower brakes for a gap that is not there) and +1.5 m (farther, within the
# fusion's association tolerance of 2 m: the follower trusts a gap 1.5 m too large). A larger
# positive offset is no threat: the follower's radar sees cav1 clearly closer and the fusion drops
# the beacon already (docs/misbehaviour.md, "What is not detected").
#
# To add an attack kind: give it its own axis on `attackers.0.<field>` of a `set:` attacker of
# that kind in a copy of this file, or swap the `set:` attacker (the grid's `offset_m` axis is the
# constant offset's field). 80 s (the attack runs 50 s of it), a channel of PDR 0.9 so the seeds
# differ. 3 offsets x 2 x 4 controllers x 2 seeds = 48 runs, in process (the batch engine does not
# step attackers).
name: attack-detection
description: >-
  Constant position offset of cav1 from t = 30 s {-10, -5, +1.5 m} x misbehaviour detection {off, on}
  x IADM / IDM / ACC / CACC on paper-platoon (80 s, PDR 0.9) x 2 seeds.
scenario: paper-platoon
set:
  duration_s: 80
  channel.pdr.value: 0.9
  attackers: [{kind: constant_position_offset, vehicle: cav1, offset_m: -10, from_s: 30}]
grid:
  - {name: offset_m, path: attackers.0.offset_m, values: [-10, -5, 1.5]}
  - {name: detection, path: vehicles.*.misbehaviour.enabled, values: [false, true]}
  - {name: controller, path: vehicles.*.controller.model, values: [iadm, idm, acc, cacc]}
seeds: 2
report:
  compare: detection
  side_by_side: [collision_rate, min_gap_m, ttc_below_3s_s, speed_error_l1, detection_tpr, detection_fpr,
                 time_to_detect_s]
  overview: {x: offset_m, metrics: [collision_rate, min_gap_m, ttc_below_3s_s, speed_error_l1]}
