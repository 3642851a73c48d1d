"""Layer 7, studies built on many runs: the paper's experiments and figures (``paper.py``,
``figures.py``), the reading search (``readings.py``), and sweeps over a grid of scenarios
(``sweep_spec.py``: the sweep file; ``sweep.py``: running it; ``sweep_report.py``: its report). It
may import every layer below it (config, common, bus, engines, record, procs) and the pure core.
"""
