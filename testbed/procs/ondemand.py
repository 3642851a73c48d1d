"""Verification on demand (``security.verify: on_demand``, the default; docs/security.md): a vehicle
checks the signature of a beacon only when its content could change what the vehicle computes,
as ETSI TS 103 097 / IEEE 1609.2 practice allows ("verify on demand"), with the trajectories of
verifying every beacon as it comes in, bit for bit.

What a vehicle's step reads of its beacon store (``vehicles.vehicle.decide`` and
``vehicles.attacks.transmit``, the only readers):

* ``vehicles.perception.v2x_estimate``: the nearest sender ahead by its newest fresh beacon, within
  ``s_comm``. The controllers (IADM, IDM, ACC, CACC, Ploeg and every registered model) see the
  store only through it: the fused gap and speed, and for the extended models the estimate's
  acceleration and freshness; none reads a platoon leader's beacon. Which sender that is follows
  from every sender's beacon (a forged beacon of any sender could claim to be nearer), so the
  store is not narrowed to "the predecessor" (which also changes in mixed traffic): the senders
  are verified in order of the nearest gap any of their candidate beacons could give, until every
  one left is certainly farther than the nearest verified one (``settle``).
* misbehaviour detection (``vehicles.misbehaviour.step``) checks and scores every sender's new
  beacon: a vehicle that runs it verifies every beacon (``needs_all``);
* a replaying attacker (``vehicles.attacks``, kind ``replay``) reads its victims' entries and keeps
  their signatures: its victims' beacons are verified every step (``eager``).

A beacon passes ``pki.Verifier.precheck`` (signed, a certified signer that is its sender, inside
the freshness window; no cryptography) as it comes in, exactly as with verify-all, so those
counts are the same. The rest (``Verifier.finish``: replay, signature) waits: per sender, the
beacons that came in (in arrival order) and, of those due into the store, the candidates (in the
order they became due). A sender is *settled* when every beacon of it that came in is finished
(in arrival order, at its arrival time: the replay memory is per sender, so this is what checking
each on arrival gives) and its due candidates are folded into the store in their due order by
``newest_beacons``' rule; the store keeps its senders in the order of each one's first accepted
beacon (the order verify-all's store has: ``v2x_estimate`` breaks a tie of gaps by it).

``settle(store, position, t)`` before each decision: the eager senders, then, for the others with
candidates, the nearest gap any candidate or the current entry could give (``gap_of``: the
operations of ``v2x_estimate``): in increasing order, each sender whose bound is not greater than the nearest
settled gap is settled. A sender left unsettled cannot be nearer than (nor tie with) the one the
estimate picks, whichever of its candidates are valid: the estimate, and so every number, is
verify-all's. A candidate past the V2X timeout at a step time (the window: ``v2x_estimate``
ignores it from then on) of a sender that already has an entry is dropped unverified: skipped.
A forged or replayed beacon of a sender that is read is finished and dropped and counted as with
verify-all (a forgery that reuses the sequence number of a real beacon a skipped one carried may
be counted ``bad_signature`` rather than ``replayed``: dropped either way).

Checked as they come in: the senders the last decision read (those ``settle`` settled, and the
sender of the entry the estimate picked: ``hot``), the eager ones, and the senders not yet in the
store (their beacons up to the first accepted one are all finished anyway, by ``settle`` or when
they go stale: at 0.5 s every vehicle would check every other's first beacons at one slot) have
each beacon finished in ``arrive``, as verify-all does, instead of at a decision. Finishing a sender's beacons in
arrival order at their arrival times gives the same outcome whenever it happens (the replay
memory is per sender), so the numbers do not change; what moves is when the check runs: in real
time a receiver takes its bundles as they come in over the step, so its predecessor's checks no
longer all run at the step's slot, when every vehicle wakes to decide (``early`` counts them).

Counts: ``skipped``, the beacons that passed the precheck and were never finished (dropped
unverified, or not read by the time of the count).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from testbed.config.plan import VERIFY_MODES
from vehicles.perception import Beacon, extrapolate
from vehicles.scripted import ScriptedParams
from vehicles.vehicle import VehicleSpec, watching

MODES = VERIFY_MODES


def gap_of(beacon: Beacon, own_position_m: float, now_s: float, v2x) -> float | None:
    """The gap ``v2x_estimate`` gives ``beacon`` alone (None: it would not pick it: too old, not
    ahead, out of range), with its operations (tests/unit/test_verify_on_demand.py holds them equal)."""
    age = now_s - beacon.gen_time_s
    if age > v2x.timeout_s + 1e-9:
        return None
    position, _ = extrapolate(beacon, max(age, 0.0), v2x.extrapolation)
    if position <= own_position_m:
        return None
    gap = position - beacon.length_m - own_position_m
    return gap if gap <= v2x.range_m else None


def needs_all(spec: VehicleSpec) -> bool:
    """Whether ``spec``'s step reads every sender's beacon (misbehaviour detection scores each)."""
    return watching(spec)


def reads_estimate(spec: VehicleSpec) -> bool:
    """Whether ``spec``'s decision reads the V2X estimate (a V2X receiver that is not scripted)."""
    return spec.v2x is not None and not isinstance(spec.controller, ScriptedParams)


def eager_senders(spec: VehicleSpec) -> frozenset[str]:
    """The senders whose entries ``spec`` reads every step whatever the estimate: its replay victims."""
    return frozenset(a.victim for a in spec.attacks if a.kind == "replay")


@dataclass(eq=False, slots=True)
class Pending:
    """A beacon that passed the precheck: its auth, its arrival time on the run's clock (the
    ``now_s`` it is finished at), its order of arrival; ``status``: None (not finished), else the
    ``Verifier.finish`` outcome ("" accepted)."""

    beacon: Beacon
    auth: object
    now_s: float
    order: int
    status: str | None = None
    due_order: int = -1  # the order it became due into the store (-1: not yet)


@dataclass(slots=True)
class OnDemand:
    """The deferred verification of one vehicle (``verifier``: its ``pki.Verifier``)."""

    spec: VehicleSpec
    verifier: object
    on_accept: object = None  # called with (beacon, auth) of each accepted beacon (replay victims' signatures)
    eager: frozenset = frozenset()
    arrived: dict = field(default_factory=dict)  # sender -> [Pending] not finished, in arrival order
    candidates: dict = field(default_factory=dict)  # sender -> [Pending] due, not folded, in due order
    first: dict = field(default_factory=dict)  # sender -> due order of its first accepted beacon
    n_arrived: int = 0
    n_due: int = 0
    skipped: int = 0
    hot: frozenset = frozenset()  # the senders the last decision read: verified as their beacons come in
    early: int = 0  # beacons finished as they came in (``hot`` and ``eager`` senders)

    @classmethod
    def of(cls, spec: VehicleSpec, verifier, on_accept=None) -> OnDemand:
        return cls(spec, verifier, on_accept, eager_senders(spec))

    # ---------------------------------------------------------------- in
    def arrive(self, beacon: Beacon, auth, now_s: float) -> Pending | None:
        """A beacon handed to the vehicle at run-clock ``now_s``: prechecked now (None: dropped,
        counted), else kept to be finished if it is read."""
        if self.verifier.precheck(beacon, auth, now_s) is not None:
            return None
        p = Pending(beacon, auth, now_s, self.n_arrived)
        self.n_arrived += 1
        self.arrived.setdefault(beacon.sender, []).append(p)
        s = beacon.sender
        if s in self.hot or s in self.eager or s not in self.first:
            self.early += len(self.arrived[s])
            self.finish(s)  # now, not at the decision: the check off the step's slot
        return p

    def due(self, store: dict, p: Pending) -> dict:
        """``p`` is due into the store (verify-all's ``newest_beacons`` of it): folded at once when
        its sender is settled and it is finished, else kept as a candidate; returns the store."""
        p.due_order = self.n_due
        self.n_due += 1
        s = p.beacon.sender
        waiting = self.candidates.get(s)
        if waiting or p.status is None:
            if waiting is None:
                self.candidates[s] = [p]
            else:
                waiting.append(p)
            return store
        return self._fold(store, s, [p])

    # ---------------------------------------------------------------- settling
    def finish(self, sender: str) -> None:
        """Finish every beacon of ``sender`` that came in, in arrival order."""
        items = self.arrived.pop(sender, None)
        if not items:
            return
        v, on_accept = self.verifier, self.on_accept
        for p in items:
            reason = v.finish(p.beacon, p.auth, p.now_s)
            p.status = "" if reason is None else reason
            if reason is None and on_accept is not None:
                on_accept(p.beacon, p.auth)

    def _fold(self, store: dict, sender: str, items) -> dict:
        """The accepted ones of ``items`` (finished, in due order) into ``store`` (strict newer wins)."""
        old = store.get(sender)
        new = old
        first = None
        for p in items:
            if p.status != "":
                continue
            if first is None:
                first = p.due_order
            if new is None or p.beacon.gen_time_s > new.gen_time_s:
                new = p.beacon
        if new is old:
            return store
        if old is not None:
            store[sender] = new
            return store
        self.first[sender] = first
        store[sender] = new
        if any(self.first.get(s, -1) > first for s in store if s != sender):  # keep verify-all's order
            store = {s: store[s] for s in sorted(store, key=lambda s: self.first[s])}
        return store

    def settle_sender(self, store: dict, sender: str) -> dict:
        self.finish(sender)
        items = self.candidates.pop(sender, None)
        return self._fold(store, sender, items) if items else store

    def settle(self, store: dict, position_m: float, t_s: float) -> dict:
        """The store as verify-all would hand ``decide`` at step time ``t_s`` (own front bumper at
        ``position_m``), verifying only what the step reads; returns it (the entries of senders not
        read may be older than verify-all's: they cannot change a number)."""
        spec = self.spec
        for s in self.eager:
            if s in self.arrived or s in self.candidates:
                store = self.settle_sender(store, s)
        if needs_all(spec):
            for s in list(self.candidates):
                store = self.settle_sender(store, s)
            return store
        if not self.candidates:
            if not self.hot and reads_estimate(spec):  # every beacon folded as it came in (a first step)
                self.hot = self._nearest(store, position_m, t_s, spec.v2x)
            return store
        if reads_estimate(spec):
            v2x = spec.v2x
            candidates = self.candidates
            best = None  # the nearest gap of the settled senders' entries
            for s, b in store.items():
                if s not in candidates:
                    g = gap_of(b, position_m, t_s, v2x)
                    if g is not None and (best is None or g < best):
                        best = g
            bounds = []
            for s, items in candidates.items():
                low = None
                for p in items:
                    g = gap_of(p.beacon, position_m, t_s, v2x)
                    if g is not None and (low is None or g < low):
                        low = g
                b = store.get(s)
                g = None if b is None else gap_of(b, position_m, t_s, v2x)
                if g is not None and (low is None or g < low):
                    low = g
                if low is not None:
                    bounds.append((low, s))
            bounds.sort()
            read = []
            for low, s in bounds:
                if best is not None and low > best:
                    break
                store = self.settle_sender(store, s)
                read.append(s)
                b = store.get(s)
                g = None if b is None else gap_of(b, position_m, t_s, v2x)
                if g is not None and (best is None or g < best):
                    best = g
            self.hot = frozenset(read) | self._nearest(store, position_m, t_s, v2x)
            timeout = v2x.timeout_s
        else:
            timeout = self.verifier.window_s
        return self._drop_stale(store, t_s, timeout)

    @staticmethod
    def _nearest(store: dict, position_m: float, t_s: float, v2x) -> frozenset:
        """The sender of the store's nearest entry (the one ``v2x_estimate`` picks), as a set."""
        best, who = None, frozenset()
        for s, b in store.items():
            g = gap_of(b, position_m, t_s, v2x)
            if g is not None and (best is None or g < best):
                best, who = g, frozenset((s,))
        return who

    def _drop_stale(self, store: dict, t_s: float, timeout_s: float) -> dict:
        """Candidates past the timeout at ``t_s`` (``v2x_estimate``'s test: never read again) are
        dropped unverified, of senders that have an entry (one without is finished: its first
        accepted beacon places it in the store's order)."""
        for s in list(self.candidates):
            items = self.candidates[s]
            if not any(t_s - p.beacon.gen_time_s > timeout_s + 1e-9 for p in items):
                continue
            if s not in store:
                store = self.settle_sender(store, s)
                continue
            keep = [p for p in items if not t_s - p.beacon.gen_time_s > timeout_s + 1e-9]
            gone = set(items).difference(keep)  # Pending hashes by identity
            arrived = self.arrived.get(s)
            if arrived:
                rest = [p for p in arrived if p not in gone]
                self.skipped += len(arrived) - len(rest)
                if rest:
                    self.arrived[s] = rest
                else:
                    del self.arrived[s]
            if keep:
                self.candidates[s] = keep
            else:
                del self.candidates[s]
        return store

    def counts(self) -> dict:
        """``skipped``: beacons that passed the precheck and were never finished (so far)."""
        return {"skipped": self.skipped + sum(len(v) for v in self.arrived.values())}
