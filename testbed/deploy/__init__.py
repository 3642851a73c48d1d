"""Layer 8, deployment: a run as Docker Compose services with per-process Zenoh users and ACLs
(``compose.py``). It may import every layer below it and the pure core.
"""
