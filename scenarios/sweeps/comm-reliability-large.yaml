# The research-scale twin of comm-reliability (issue #20, docs/sweeps.md): the same five
# controllers, channels and report on paper-perturbation, 80 seeds per cell and a PDR axis every
# value of which is feasible with every burst length (Gilbert-Elliott needs
# mean_burst_len >= (1 - pdr) / pdr: 0.67 at PDR 0.6), so no cell is skipped:
# 5 controllers x 5 PDRs x 3 burst lengths x 3 latencies = 225 cells x 80 seeds = 18,000 runs.
# `python -m bench sweep` times it (bench/sweep.py).
name: comm-reliability-large
description: >-
  IADM vs IDM vs ACC vs CACC vs Ploeg on paper-perturbation: PDR {1.0, 0.9, 0.8, 0.7, 0.6} x mean
  burst length {1, 3, 10} (Gilbert-Elliott) x constant latency {0.02, 0.1, 0.3} s x 80 seeds
  (18,000 runs).
scenario: paper-perturbation
set:
  channel.drops: {kind: gilbert_elliott, mean_burst_len: 1}
grid:
  - {name: controller, path: vehicles.*.controller.model, values: [iadm, idm, acc, cacc, ploeg]}
  - {name: pdr, path: channel.pdr.value, values: [1.0, 0.9, 0.8, 0.7, 0.6]}
  - {name: burst, path: channel.drops.mean_burst_len, values: [1, 3, 10]}
  - {name: latency_s, path: channel.latency.value_s, values: [0.02, 0.1, 0.3]}
seeds: 80
infeasible: skip
report:
  compare: controller
  overview: {x: pdr, metrics: [collision_rate, min_gap_m, ttc_below_3s_s, max_speed_peak_ratio]}
  heatmap: {x: burst, y: pdr, metrics: [collision_rate, speed_error_l1]}
  line: {x: pdr, hue: controller, metrics: [collision_rate, speed_error_l1, min_gap_m, ttc_below_3s_s,
                                            max_speed_peak_ratio, sensor_fallback_share]}
