"""The one constant of delivery timing that processes without the channel library need.

``DUE_EPS_S``: a packet with delivery time ``t`` is due at ``now_s`` when ``t <= now_s + DUE_EPS_S``
(``channel.link.Link.pop_due``; a real-time vehicle releases a held beacon to its controller at step
k by the same rule). Kept apart from channel/link.py so that the vehicle process, which must not load
numpy or pydantic (tests/unit/test_lean_vehicle.py), can share it.
"""

DUE_EPS_S = 1e-9
