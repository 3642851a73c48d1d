"""Zenoh's shared-memory transport is off in every session of a run (testbed/bus/zenoh_conf.py).

Zenoh 1.10 would otherwise move each message above 3 KiB into a 16 MiB pool in /dev/shm per
sending process, mapped by every receiver (a real-time vehicle's RSS 82 MiB instead of 46). The
test sends a 64 KiB message through a router on 127.0.0.1 and looks for a Zenoh pool in this
process's memory map; with ``shared_memory=True`` the same exchange maps one, so the check can fail.
"""

from __future__ import annotations

import queue

import pytest
import zenoh

from testbed.bus.zenoh_conf import client_config, endpoint, free_port, router_config


def _zenoh_shm_mappings() -> list[str]:
    with open("/proc/self/maps") as f:
        return [line.split()[-1] for line in f if "/dev/shm/" in line and line.rstrip().endswith(".zenoh")]


def _exchange(shared_memory: bool) -> tuple[int, list[str]]:
    """Send 64 KiB from one client to another through a router: the payload size received and the
    Zenoh pools mapped meanwhile (a pool stays mapped in the process after its session closes)."""
    before = set(_zenoh_shm_mappings())
    ep = endpoint(free_port())
    got: queue.Queue[int] = queue.Queue()
    with zenoh.open(router_config(ep, shared_memory=shared_memory)), \
            zenoh.open(client_config(ep, shared_memory=shared_memory)) as rx, \
            zenoh.open(client_config(ep, shared_memory=shared_memory)) as tx:
        ready: queue.Queue[bool] = queue.Queue()
        rx.declare_subscriber("shm-test/ready", lambda s: ready.put(True))
        sub = rx.declare_subscriber("shm-test/big", lambda s: got.put(len(s.payload.to_bytes())))
        pub = tx.declare_publisher("shm-test/ready")
        while True:  # the subscriber's declaration reaches the router: then the big one
            pub.put(b"1")
            try:
                ready.get(timeout=0.05)
                break
            except queue.Empty:
                continue
        tx.put("shm-test/big", bytes(65536))
        n = got.get(timeout=10)
        mapped = sorted(set(_zenoh_shm_mappings()) - before)
        sub.undeclare()
    return n, mapped


def test_sessions_of_a_run_map_no_shared_memory_pool():
    n, mapped = _exchange(shared_memory=False)
    assert n == 65536
    assert mapped == []


def test_the_check_sees_a_pool_when_shared_memory_is_on():
    n, mapped = _exchange(shared_memory=True)
    assert n == 65536
    if not mapped:
        pytest.fail("Zenoh mapped no /dev/shm pool with shared memory on: the other test proves nothing")
