# IADM, IDM, SUMO's ACC and CACC and Ploeg's CACC on paper-perturbation over an unreliable V2X
# channel (issues #7 and #15, docs/sweeps.md).
#
# Every link runs a Gilbert-Elliott loss process parametrised by the PDR and the mean burst length
# (r = 1 / mean_burst_len, p = r (1 - pdr) / pdr, so the stationary loss is 1 - pdr), and a
# constant latency. PDR 0.4 with mean burst length 1 is infeasible (isolated losses cannot take
# 60 % of the packets: it needs mean_burst_len >= (1 - pdr) / pdr = 1.5), so those cells are
# skipped and listed in the report (5 controllers x 3 latencies = 15 cells): 210 cells x 20 seeds =
# 4,200 runs of the 225 x 20 = 4,500 of the full grid.
#
# A controller switch keeps the fields the new model has: max_accel_mps2 / max_decel_mps2 1.5 and
# free_flow_speed_mps 25 (IDM); ACC and CACC keep 1.5 / 1.5 as their accel / decel, the other
# parameters (time gaps ACC 1.0 s, CACC 1.0 s, Ploeg 0.7 s, desired speed 25 m/s) are each model's
# defaults (docs/model.md).
name: comm-reliability
description: >-
  IADM vs IDM vs ACC vs CACC vs Ploeg on paper-perturbation: PDR {1.0, 0.9, 0.8, 0.6, 0.4} x mean
  burst length {1, 3, 10} (Gilbert-Elliott) x constant latency {0.02, 0.1, 0.3} s x 20 seeds.
scenario: paper-perturbation
set:
  channel.drops: {kind: gilbert_elliott, mean_burst_len: 1}
grid:
  - {name: controller, path: vehicles.*.controller.model, values: [iadm, idm, acc, cacc, ploeg]}
  - {name: pdr, path: channel.pdr.value, values: [1.0, 0.9, 0.8, 0.6, 0.4]}
  - {name: burst, path: channel.drops.mean_burst_len, values: [1, 3, 10]}
  - {name: latency_s, path: channel.latency.value_s, values: [0.02, 0.1, 0.3]}
seeds: 20
infeasible: skip
report:
  compare: controller
  overview: {x: pdr, metrics: [collision_rate, min_gap_m, ttc_below_3s_s, max_speed_peak_ratio]}
  heatmap: {x: burst, y: pdr, metrics: [collision_rate, speed_error_l1]}
  line: {x: pdr, hue: controller, metrics: [collision_rate, speed_error_l1, min_gap_m, ttc_below_3s_s,
                                            max_speed_peak_ratio, sensor_fallback_share]}
