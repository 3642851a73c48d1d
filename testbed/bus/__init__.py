"""Layer 3, the bus: every Zenoh key expression and the process names (``keys.py``), the
message formats on it (``messages.py``), the Zenoh session and router configuration
(``zenoh_conf.py``) and who may publish what (``access.py``). It may import the pure core and the
layers below it (config, common); in practice it needs only vehicles/.
"""
