"""Layer 1, scenario and configuration: the typed scenario (``scenario.py``: pydantic models,
built-in scenarios, ``--set`` overrides, the vehicle specs a run is made of) and the YAML reader
that gives every error its file and line (``yamlsource.py``). It may import the pure core
(vehicles/, channel/) and nothing else of testbed/ (the layer order: testbed/__init__.py).
"""
