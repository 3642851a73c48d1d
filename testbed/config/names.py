"""The names of the processes of a multi-process run, besides the vehicles: the ``alive/<process>``
token, the Zenoh user (testbed/bus/access.py) and the compose service of each. A vehicle may not take
one of them as its id (the scenario refuses it), or it would replace that process on the bus."""

COORDINATOR, CHANNEL, RECORDER = "coordinator", "channel", "recorder"
LAUNCHER = "launcher"  # the testbed run command, when a test or tool waits for every process
ROUTER, VIEWER = "router", "viewer"  # compose services
PROCESS_NAMES = (COORDINATOR, CHANNEL, RECORDER, LAUNCHER, ROUTER, VIEWER)
