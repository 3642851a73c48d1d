# IADM vs IDM on paper-perturbation over an unreliable V2X channel (issue #7, docs/sweeps.md).
#
# Every link runs a Gilbert-Elliott loss process parametrised by the PDR and the mean burst length
# (r = 1 / mean_burst_len, p = r (1 - pdr) / pdr, so the stationary loss is 1 - pdr), and a
# constant latency. PDR 0.4 with mean burst length 1 is infeasible (isolated losses cannot take
# 60 % of the packets: it needs mean_burst_len >= (1 - pdr) / pdr = 1.5), so those cells are
# skipped and listed in the report (2 controllers x 3 latencies = 6 cells): 84 cells x 20 seeds =
# 1,680 runs of the 90 x 20 = 1,800 of the full grid.
name: comm-reliability
description: >-
  IADM vs IDM on paper-perturbation: PDR {1.0, 0.9, 0.8, 0.6, 0.4} x mean burst length {1, 3, 10}
  (Gilbert-Elliott) x constant latency {0.02, 0.1, 0.3} s x 20 seeds.
scenario: paper-perturbation
set:
  channel.drops: {kind: gilbert_elliott, mean_burst_len: 1}
grid:
  - {name: controller, path: vehicles.*.controller.model, values: [iadm, idm]}
  - {name: pdr, path: channel.pdr.value, values: [1.0, 0.9, 0.8, 0.6, 0.4]}
  - {name: burst, path: channel.drops.mean_burst_len, values: [1, 3, 10]}
  - {name: latency_s, path: channel.latency.value_s, values: [0.02, 0.1, 0.3]}
seeds: 20
infeasible: skip
report:
  compare: controller
  heatmap: {x: burst, y: pdr, metrics: [collision_rate, speed_error_l1]}
  line: {x: pdr, hue: controller, metrics: [collision_rate, speed_error_l1, min_gap_m, sensor_fallback_share]}
