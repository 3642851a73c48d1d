"""Layer 4, the engines that run a scenario: in one process, step by step (``inprocess.py``),
many replicas at once on arrays (``batch.py``), and the launcher of a multi-process run
(``lockstep.py``), which starts the processes of testbed/procs by command line and never imports
them. It may import the pure core, config, common and bus.
"""
