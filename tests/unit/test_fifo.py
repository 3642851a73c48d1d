"""``testbed.procs.Fifo``, the inbox queue: an item wakes a waiting ``take`` only if the consumer needs
it now (quiet kinds never, counted kinds once ``want`` of them came, the others at once); nothing is
ever lost or reordered, and with the defaults it is a plain queue."""

from __future__ import annotations

import queue
import threading
import time

import pytest

from testbed.procs import Fifo
from testbed.procs.busio import Item


def _later(delay_s: float, fn, *args) -> threading.Timer:
    t = threading.Timer(delay_s, fn, args)
    t.start()
    return t


def _item(kind: str, key: str = "cav1") -> Item:
    return Item(kind, key, b"", 0.0)


def test_by_default_every_item_wakes_it_at_once():
    q = Fifo()
    _later(0.05, q.put, _item("state"))
    t = time.monotonic()
    assert q.take(5.0).kind == "state"
    assert time.monotonic() - t < 2.0


def test_a_quiet_item_waits_for_the_next_waking_one_and_keeps_its_place():
    q = Fifo(quiet=("state",))
    _later(0.05, q.put, _item("state", "a"))
    _later(0.4, q.put, _item("tx", "b"))
    t = time.monotonic()
    first = q.take(5.0)
    waited = time.monotonic() - t
    assert (first.kind, first.key) == ("state", "a") and 0.3 < waited < 3.0  # woken by the tx, not the state
    assert q.take(0.0).kind == "tx"  # in order, nothing lost


def test_quiet_items_are_taken_at_the_timeout():
    q = Fifo(quiet=("state",))
    _later(0.02, q.put, _item("state"))
    t = time.monotonic()
    assert q.take(0.3).kind == "state" and time.monotonic() - t >= 0.25
    with pytest.raises(queue.Empty):
        q.take(0.05)


def test_counted_items_wake_it_once_want_of_them_came():
    q = Fifo(counted=("truth",))
    for i in range(3):
        _later(0.1 * (i + 1), q.put, _item("truth", f"v{i}"))
    t = time.monotonic()
    assert q.take(5.0, want=3).key == "v0"
    assert 0.25 < time.monotonic() - t < 3.0  # after the third, not the first
    assert [q.take(0.0).key for _ in range(2)] == ["v1", "v2"]


def test_another_kind_wakes_a_counted_wait_at_once():
    q = Fifo(counted=("truth",))
    _later(0.05, q.put, _item("gone", "cav2"))
    t = time.monotonic()
    assert q.take(5.0, want=10).kind == "gone" and time.monotonic() - t < 2.0


def test_a_wait_for_every_item_wakes_on_a_quiet_one():
    q = Fifo(quiet=("state",), counted=("truth",))
    _later(0.05, q.put, _item("state"))
    t = time.monotonic()
    assert q.take(5.0, want=5, every=True).kind == "state" and time.monotonic() - t < 2.0


def test_tuples_are_sorted_by_their_first_field():
    q = Fifo(counted=("bus",))
    q.put(("bus", 1))
    q.put(("ctl", 2))
    assert q.take(0.0) == ("bus", 1) and q.take(0.0) == ("ctl", 2)


def test_put_many_keeps_the_order_and_wakes_as_its_items_would():
    # the parts of a lockstep step message (busio.step_feeder): state (quiet), truth (counted), tx
    q = Fifo(quiet=("state",), counted=("truth",))
    _later(0.05, q.put_many, [_item("state", "a"), _item("truth", "a")])  # one of two truths: no wake-up
    _later(0.4, q.put_many, [_item("state", "b"), _item("truth", "b")])  # the second: wakes it
    t = time.monotonic()
    first = q.take(5.0, want=2)
    assert (first.kind, first.key) == ("state", "a") and 0.3 < time.monotonic() - t < 3.0
    assert [(i.kind, i.key) for i in (q.take(0.0) for _ in range(3))] == [("truth", "a"), ("state", "b"),
                                                                         ("truth", "b")]
    _later(0.05, q.put_many, [_item("state", "c"), _item("tx", "c")])  # a beacon wakes it at once
    t = time.monotonic()
    assert q.take(5.0, want=5).key == "c" and time.monotonic() - t < 2.0
    assert q.take(0.0).kind == "tx" and q.qsize() == 0


# --- Inbox.get_until: a deadline that has passed still hands over what arrived by it -------------
def _arrived(kind: str, at_unix_s: float) -> Item:
    return Item(kind, "cav1", b"", at_unix_s)


def test_get_until_a_passed_deadline_returns_what_arrived_by_it_in_order_then_none():
    """A loop running behind (its deadline already past) takes its input in arrival order and
    judges it by its arrival, as the fake bus does: the items that arrived by the deadline, then
    None at once (the one that came after it stays queued), with no wait."""
    from testbed.procs import Inbox

    inbox = Inbox(max_wall_s=60)
    now = time.time()
    deadline = now - 1.0  # passed a second ago
    for kind, at in (("truth", deadline - 0.2), ("tx", deadline), ("state", deadline + 0.5)):
        inbox.q.put(_arrived(kind, at))
    t = time.monotonic()
    got = [inbox.get_until(deadline, "input"), inbox.get_until(deadline, "input"), inbox.get_until(deadline, "input")]
    assert time.monotonic() - t < 0.5  # nothing waited for the (passed) deadline
    assert [g.kind if g is not None else None for g in got] == ["truth", "tx", None]
    assert inbox.get_until(now + 5.0, "input").kind == "state"  # kept, in its place
    assert inbox.get_until(deadline, "input") is None  # empty


def test_get_until_a_future_deadline_waits_for_an_item_and_returns_none_at_the_deadline():
    from testbed.procs import Inbox

    inbox = Inbox(max_wall_s=60)
    _later(0.05, inbox.q.put, _arrived("rx", time.time() + 0.05))
    assert inbox.get_until(time.time() + 5.0, "input").kind == "rx"
    t = time.time()
    assert inbox.get_until(t + 0.1, "input") is None
    assert time.time() >= t + 0.1
