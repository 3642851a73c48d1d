"""The batch engine: many replicas of one scenario layout stepped together as numpy arrays.

Replicas that share a *layout* (the same vehicle ids, roles, controller models, who is connected,
who has a sensor or a V2X receiver, the same step, duration and integration rule) are stepped as
``(replicas x vehicles)`` arrays and their links as ``(replicas x links)`` arrays. Everything else
may differ per replica: the seed, every channel parameter of every link, every controller, sensor,
V2X and fusion parameter, initial positions, speeds and lengths, the scripted profiles.

This module is the stepping only; the array forms it steps live with their scalar twins:

* the controllers: each registered model's ``step_arrays`` (``vehicles/registry.py``;
  ``vehicles/iadm.py``, ``vehicles/idm.py``), one call per model on its vehicles' columns;
* perception: ``vehicles.perception.sense_arrays`` and ``fuse_arrays`` beside ``sense_leader`` and ``fuse``;
* the channel: ``channel.arrays.ChannelArrays`` (every link of every replica) beside ``channel.link.Link``;
* the exact twins of Python's float operations: ``vehicles/exact.py``.

The engine runs the five phases of ``testbed.engines.inprocess`` (tx, deliver, sense, decide, integrate) with
the same equations in the same floating-point order, so it reproduces the in-process engine bit for
bit on the same seed (the tests ask for 1e-9 relative and get 0):

* every random draw is pre-drawn from the same seeded streams: per link the loss uniforms
  (``rng_for(seed, Purpose.LINK_LOSS, s, r)``), the latency samples (``rng_for(seed,
  Purpose.LINK_LATENCY, s, r)``, the k-th delivered packet gets the k-th sample), per vehicle the
  sensor noise (``rng_for(seed, Purpose.SENSOR, id)``, two normals per step). numpy's array draws equal the
  sequential scalar draws for every distribution used (pinned by ``tests/unit/test_batch.py``);
  the truncated normal keeps the non-negative values of the normal stream, which is exactly what
  the scalar rejection loop consumes;
* the drop models (Bernoulli, Gilbert-Elliott, empirical bursts) are stepped as arrays over links,
  each reading its own pre-drawn uniforms through a per-link pointer (``channel.arrays``);
* the sensor's leader (``sense_leader``: the smallest gap ``position - length - own`` ahead, the
  first in scenario order on ties) and the true leader come from one stable argsort of the
  positions per step (``sense_arrays``, O(V log V)); a row where two gaps could round to the same
  value is scanned in full;
* transcendental functions whose numpy version is not the C library's: ``tanh`` (eqs. 16-17) is
  evaluated with the C library's own formula on numpy's ``expm1`` where a self-check shows that
  this reproduces ``math.tanh`` (else element by element with ``math.tanh``), ``pow`` with
  exponent 2 (eq. 32) with ``np.power`` and an array exponent, ``exp`` (logistic PDR) with
  ``math.exp``;
* Python's ``min``/``max`` are mirrored exactly (``pymin``/``pymax``), ties included.

The only difference left: where two V2X senders give exactly the same extrapolated gap, the scalar
engine keeps the one it received first, this engine the one whose link comes first; an exact tie of
two different vehicles' floating-point gaps does not happen in practice.

Where numba is installed and every controller is a built-in model (IADM, IDM, ACC, CACC, Ploeg),
the step after the channel's send and deliver is one call of a compiled kernel
(``testbed.engines.kernels``: the same operations in the same order, the same bytes;
``run_batch(kernel=)``, ``TESTBED_BATCH_KERNEL``); this module's numpy body is the fallback and the
reference the kernel is tested against.

Pure core: no Zenoh, Rerun, MCAP or YAML.
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
from collections.abc import Sequence

import numpy as np

from channel.arrays import BatchLink, ChannelArrays, populated_empty, rng_cached
from channel.models import (
    LatencyConstant,
    PdrConstant,
)
from channel.seeding import Purpose
from testbed.common.result import INTERNAL_KEYS, RunResult, VehicleTrace
from testbed.config.scenario import Scenario, time_at, vehicle_specs
from vehicles import registry
from vehicles.exact import filled, pymax
from vehicles.perception import (
    POLICIES,
    SCRIPT,
    SOURCE_NAMES,
    fuse_arrays,
    sense_arrays,
)
from vehicles.scripted import scripted_speed_mps
from vehicles.vehicle import VehicleSpec

MODE = "batch"
BOUND_NAMES = (*registry.bound_names(), "script")  # every registered model's, and a scripted vehicle's
B_SCRIPT = BOUND_NAMES.index("script")
MEMORY_BUDGET_BYTES = 1536 * 2**20  # one array batch's working set (run_batch sizes batches by it)
BLOCK = 128  # steps buffered before the traces are written out (replica-major) in one copy


SUB_BATCHES_PER_THREAD = 4  # on T threads, 4 T sub-batches: a set-up (under the GIL) beside another one's step
_trace_array = populated_empty  # a batch's traces: their pages supplied at once


class BatchError(ValueError):
    """Scenarios that cannot be stepped together (different layouts)."""


def _nothing(shape: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(found, gap, speed) where nothing is found: false, inf, nan (read-only, made once)."""
    return filled(shape, False, bool), filled(shape, math.inf), filled(shape, math.nan)


def _in_columns(shape: tuple, cols, found, gap, speed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(found, gap, speed) of every driven vehicle from those of some of them (columns ``cols``);
    the others found nothing."""
    f, g, v = np.zeros(shape, dtype=bool), np.full(shape, math.inf), np.full(shape, math.nan)
    f[:, cols], g[:, cols], v[:, cols] = found, gap, speed
    return f, g, v


# ---------------------------------------------------------------- parameters as arrays
def _distinct(params: Sequence[Sequence[object]]):
    """The rows of ``params`` with one entry per distinct parameter set (frozen dataclasses hash)."""
    cache: dict = {}
    return [[cache.setdefault(p, p) for p in row] for row in params]


class Labels(Sequence):
    """A read-only sequence of names stored as codes (``names[codes[i]]``): the ``leader``,
    ``source`` and ``bound`` series of a trace when ``run_batch(lists=False)``. Compares equal to
    the list of the same names; a slice is a list."""

    __slots__ = ("codes", "names")

    def __init__(self, codes: np.ndarray, names: tuple) -> None:
        self.codes, self.names = codes, names

    def __len__(self) -> int:
        return len(self.codes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return list(map(self.names.__getitem__, self.codes[i].tolist()))
        return self.names[self.codes[i]]

    def __iter__(self):
        return iter(map(self.names.__getitem__, self.codes.tolist()))

    def __eq__(self, other) -> bool:
        return isinstance(other, Sequence) and len(other) == len(self) and list(self) == list(other)

    def __repr__(self) -> str:
        return f"Labels({list(self)!r})"

    def tolist(self) -> list:
        return list(self)


class BatchView:
    """Where a run's traces live in its batch: ``arrays[key][row, column]`` (``(replicas, vehicles,
    steps)`` arrays; ``source`` as codes of ``source_names``), the columns in ``ids`` order. Set as
    ``RunResult.batch`` by the batch engine, read by ``testbed.common.metrics.compute_metrics_many``
    (the metrics of a batch's runs at once)."""

    __slots__ = ("arrays", "row", "ids", "source_names")

    def __init__(self, arrays: dict, row: int, ids: tuple, source_names: tuple) -> None:
        self.arrays, self.row, self.ids, self.source_names = arrays, row, ids, source_names


# ---------------------------------------------------------------- the layout and the stepping
def unbatchable(s: Scenario) -> str | None:
    """Why the batch engine cannot run ``s`` (None: it can): attackers and misbehaviour detection
    are stepped by the in-process engine only (a sweep runs such cells there)."""
    if s.attackers:
        return "attackers"
    if any(v.misbehaviour.enabled for v in s.vehicles):
        return "misbehaviour detection"
    return None


def layout_key(s: Scenario, specs: Sequence[VehicleSpec] | None = None) -> tuple:
    """What replicas stepped together must share (``specs``: ``vehicle_specs(s)``, if known)."""
    return (s.step_s, s.n_steps, s.integration, tuple(
        (v.id, v.role, v.controller.model, v.connected, v.v2x is None, v.sensor is None)
        for v in (vehicle_specs(s) if specs is None else specs)))


def _unique_profile_speeds(scenarios, col, times_next) -> np.ndarray:
    """(R, n+1) scripted speeds at t_k + dt, computed once per distinct (profile, initial speed)."""
    cache: dict[str, np.ndarray] = {}
    rows = []
    for s in scenarios:
        v = s.vehicles[col]
        key = repr((v.controller.profile, v.initial_speed_mps))
        if key not in cache:
            cache[key] = np.array([scripted_speed_mps(t, v.initial_speed_mps, v.controller.profile)
                                   for t in times_next])
        rows.append(cache[key])
    return np.array(rows)


def _ix(cols: Sequence[int]):
    """A column selection: a slice where the columns are consecutive, else an index array."""
    cols = list(cols)
    if cols and cols == list(range(cols[0], cols[-1] + 1)):
        return slice(cols[0], cols[-1] + 1)
    return np.asarray(cols, dtype=np.intp)


def _replica_bytes(s: Scenario, record_internals: bool, specs: Sequence[VehicleSpec] | None = None) -> int:
    """About what one replica of ``s`` holds while its batch runs (traces, channel records,
    pre-drawn draws), for sizing the batches."""
    specs = vehicle_specs(s) if specs is None else specs
    V, n1 = len(specs), s.n_steps + 1
    per_vehicle = 5 * 8 + 2 + 2 + (8 * len(INTERNAL_KEYS) if record_internals else 0)
    links = [(a.id, b.id) for a in specs if a.connected for b in specs if b.id != a.id and b.v2x is not None]
    total = V * n1 * per_vehicle + n1 * 16 * sum(v.sensor is not None and bool(v.sensor.gap_noise_std_m or v.sensor.speed_noise_std_mps) for v in specs)
    for a, b in links:
        m = s.link_model(a, b)
        total += n1 * 3  # outcome, schedule
        total += 0 if isinstance(m.latency, LatencyConstant) else 8 * n1
        total += 0 if (isinstance(m.pdr, PdrConstant) and float(m.pdr.value) == 1.0) else 16 * n1
    return total


class _Batch:
    """One layout's replicas, stepped together."""

    def __init__(self, scenarios: list[Scenario], record_internals: bool, lists: bool = True,
                 kernel: bool | None = None, specs: list | None = None) -> None:
        self.lists = lists
        self.all_specs = [vehicle_specs(s) for s in scenarios] if specs is None else specs
        keys = {layout_key(s, sp) for s, sp in zip(scenarios, self.all_specs)}
        if len(keys) != 1:
            raise BatchError("run_batch: the scenarios of one batch must share their layout")
        self.scenarios = scenarios
        self.record_internals = record_internals
        s0 = scenarios[0]
        self.specs = specs = self.all_specs[0]
        self.R, self.V = len(scenarios), len(specs)
        self.n, self.dt = s0.n_steps, s0.step_s
        self.integration = s0.integration
        self.ids = [v.id for v in specs]
        self.times = np.array([time_at(k, self.dt) for k in range(self.n + 1)])
        col = {v.id: i for i, v in enumerate(specs)}
        self.length = self._per_vehicle(lambda v: v.length_m)
        self.eq_len = bool((self.length == self.length[:, :1]).all())
        self.links = [(a.id, b.id) for a in specs if a.connected
                      for b in specs if b.id != a.id and b.v2x is not None]
        self.tx = np.array([col[a] for a, _ in self.links], dtype=np.intp)
        self.rx = np.array([col[b] for _, b in self.links], dtype=np.intp)
        self.scripted = [i for i, v in enumerate(specs) if v.role == "scripted"]
        self.driven = [i for i, v in enumerate(specs) if v.role != "scripted"]
        self._setup_perception()
        # the driven vehicles of each registered model: (model, their columns, the model's array
        # params over replicas x those vehicles, its bound codes -> BOUND_NAMES codes)
        self.controllers = []
        for model in registry.models():
            cols = [i for i in self.driven if specs[i].controller.model == model.name]
            if cols:
                params = model.arrays(_distinct([[sp[i].controller for i in cols] for sp in self.all_specs]))
                codes = np.array([BOUND_NAMES.index(b) for b in model.bounds], np.int8)
                self.controllers.append((model, cols, params, codes))
        self.need_leader_accel = any("leader_accel_mps2" in m.inputs for m, *_ in self.controllers)
        times_next = [t + self.dt for t in self.times.tolist()]
        self.script_speed = {c: _unique_profile_speeds(scenarios, c, times_next) for c in self.scripted}
        self.kernel = self._use_kernel(kernel)

    def _use_kernel(self, kernel: bool | None) -> bool:
        """Whether ``run`` steps with the compiled kernel (``testbed.engines.kernels``): asked for
        (``kernel``, else the ``TESTBED_BATCH_KERNEL`` environment variable), numba importable and
        exact here, and every controller one with a kernel (the built-in models as registered).
        numba is imported here, at the first batch, not with this module."""
        from testbed.engines import kernels  # noqa: PLC0415 - numba's import: only where it runs
        if kernel is None:
            kernel = kernels.wanted()
        if kernel is False:
            return False
        why = None
        if not kernels.available():
            why = "numba is not installed or its tanh / pow differ from Python's here"
        else:
            missing = [m.name for m, *_ in self.controllers if kernels.model_code(m) is None]
            if missing:
                why = f"no kernel for the controller models {missing}"
        if why is None:
            return True
        if kernel is True:
            raise BatchError(f"run_batch(kernel=True) / {kernels.ENV}=1: {why}")
        return False

    def _per_vehicle(self, f, cols=None) -> np.ndarray:
        cols = range(self.V) if cols is None else cols
        return np.array([[float(f(sp[c])) for c in cols] for sp in self.all_specs]).reshape(self.R, -1)

    def _setup_perception(self) -> None:
        specs, n, R, V = self.specs, self.n, self.R, self.V
        self.sens = [i for i in self.driven if specs[i].sensor is not None]
        self.noisy_gap = self.noisy_speed = False
        if self.sens:
            self.sens_range = self._per_vehicle(lambda v: v.sensor.range_m, self.sens)
            self.gap_std = self._per_vehicle(lambda v: v.sensor.gap_noise_std_m, self.sens)
            self.speed_std = self._per_vehicle(lambda v: v.sensor.speed_noise_std_mps, self.sens)
            self.noisy_gap, self.noisy_speed = bool(self.gap_std.any()), bool(self.speed_std.any())
            if self.noisy_gap or self.noisy_speed:  # else noise * 0 changes nothing: nothing drawn
                self.noise = np.zeros((n + 1, R, len(self.sens), 2))
                for r, s in enumerate(self.scenarios):
                    for j, c in enumerate(self.sens):
                        if self.gap_std[r, j] or self.speed_std[r, j]:
                            z = rng_cached(s.seed, Purpose.SENSOR, specs[c].id).standard_normal(2 * (n + 1))
                            self.noise[:, r, j, :] = z.reshape(n + 1, 2)
        self.recv = [i for i in self.driven if specs[i].v2x is not None]
        self.use_v2x = bool(self.recv and self.links)
        if self.use_v2x:
            L = len(self.links)
            per_link = lambda f: np.array([[float(f(sp[b])) for b in self.rx] for sp in self.all_specs])
            self.l_timeout = per_link(lambda v: v.v2x.timeout_s)
            self.l_timeout_eps = self.l_timeout + 1e-9
            self.l_range = per_link(lambda v: v.v2x.range_m)
            extra = np.array([[sp[b].v2x.extrapolation for b in self.rx] for sp in self.all_specs])
            self.l_none, self.l_accel = extra == "none", extra == "constant_accel"
            self.any_none, self.all_none = bool(self.l_none.any()), bool(self.l_none.all())
            self.any_accel = bool(self.l_accel.any())
            self.l_length = np.array([[sp[a].length_m for a in self.tx] for sp in self.all_specs])
            inbound = [[l for l, b in enumerate(self.rx) if b == c] for c in self.recv]
            width = max(1, max(len(x) for x in inbound))
            padded = np.array([x + [-1] * (width - len(x)) for x in inbound], dtype=np.intp)
            rows = np.arange(R)[:, None, None]
            # flat slot index r * L + l of each receiver's inbound links; R * L (an inf) where padded
            self.inbound_flat = np.where(padded[None] >= 0, rows * L + padded[None], R * L)
            self.inbound_w = np.ascontiguousarray(self.inbound_flat.transpose(2, 0, 1))  # (W, R, receivers)
            self.base = np.arange(R)[:, None] * V + self.tx[None, :]
            self.rx_flat = np.arange(R)[:, None] * V + self.rx[None, :]
            self.comp_off = (np.arange(3) * (R * V))[:, None, None]
            need = math.ceil((float(self.l_timeout.max()) + 1e-6) / self.dt) + 3
            depth = 1 << max(0, (min(need, n + 1) - 1).bit_length())
            self.ring_depth = depth
            self.times_ext = np.append(self.times, -math.inf)
        d = self.driven
        self.policy = np.array([[POLICIES.index(sp[c].fusion.policy) for c in d] for sp in self.all_specs])
        self.any_sensor_first, self.any_min = bool((self.policy == 1).any()), bool((self.policy == 2).any())
        self.assoc = self._per_vehicle(lambda v: v.fusion.association_tol_m, d)
        caps, frees = [], []
        for sp in self.all_specs:
            cap_row, free_row = [], []
            for c in d:
                v = sp[c]
                ranges = [e.range_m for e in (v.sensor, v.v2x) if e is not None]
                cap = min(ranges) if ranges else math.inf
                cap_row.append(cap)
                free_row.append({"min_range": cap, "max_range": max(ranges, default=math.inf),
                                 "infinite": math.inf}[v.fusion.free_gap])
            caps.append(cap_row)
            frees.append(free_row)
        self.cap = np.array(caps, dtype=float).reshape(R, -1)
        self.free_gap = np.array(frees, dtype=float).reshape(R, -1)

    # ------------------------------------------------------------ phases
    def _v2x(self, t, store, pos, ring):
        """``v2x_estimate`` per receiving column from the newest delivered beacons."""
        R, L = self.R, len(self.links)
        k0 = store.reshape(R, L)
        # times_ext[-1] = -inf: no beacon yet (-1) is infinitely old, never fresh
        age = t - self.times_ext.take(k0)
        fresh = age <= self.l_timeout_eps  # age is never NaN
        idx = (k0 & (self.ring_depth - 1)) * (3 * R * self.V) + self.base
        bp, bs, ba = ring.ravel().take(idx[None] + self.comp_off)
        age0 = age  # max(age, 0.0): a beacon delivered by now was generated by now, age >= 0
        if self.all_none:
            position = bp
        else:
            position = bp + bs * age0
            if self.any_none:
                position = np.where(self.l_none, bp, position)
        speed = bs
        if self.any_accel:
            sp = pymax(0.0, bs + ba * age0)
            position = np.where(self.l_accel, bp + 0.5 * (bs + sp) * age0, position)
            speed = np.where(self.l_accel, sp, bs)
        own = pos.ravel().take(self.rx_flat)
        gap = position - self.l_length - own
        # ~(position <= own): a NaN position or own gives a NaN gap, which fails gap <= range
        ok = fresh & (position > own) & (gap <= self.l_range)
        gv = self.gbuf[:R * L].reshape(R, L)
        gv.fill(math.inf)
        np.copyto(gv, gap, where=ok)
        if len(self.inbound_w) <= 8:  # few senders: a running minimum over them, first kept on ties
            inb = self.inbound_w
            est_gap = self.gbuf.take(inb[0])
            link = inb[0]
            for w in range(1, len(inb)):
                g = self.gbuf.take(inb[w])
                better = g < est_gap
                est_gap = np.where(better, g, est_gap)
                link = np.where(better, inb[w], link)
        else:
            g = self.gbuf.take(self.inbound_flat)
            est_gap = g.min(axis=2)
            j = g.argmin(axis=2)  # the first minimum: ties go to the link listed first
            link = np.take_along_axis(self.inbound_flat, j[:, :, None], axis=2)[:, :, 0]
        est_speed = speed.ravel().take(link, mode="clip")
        if self.need_leader_accel:  # the beacon's acceleration as it carries it (V2XEstimate.accel_mps2)
            self.est_accel = ba.ravel().take(link, mode="clip")
        return est_gap < math.inf, est_gap, est_speed

    def _extra(self, model, idx, cols, acc, sensed, rd_gap, est_ok, est_gap, est_accel_d) -> dict:
        """``vehicles.vehicle.extra_inputs`` for one extended model's columns (without the memory)."""
        out = {}
        if "accel_mps2" in model.inputs:
            out["accel_mps2"] = acc[:, cols]
        if "v2x_fresh" in model.inputs or "leader_accel_mps2" in model.inputs:
            with np.errstate(invalid="ignore"):  # vehicles.vehicle.v2x_fresh: what fuse_arrays keeps
                fresh = est_ok[:, idx] & ~(sensed[:, idx] & (rd_gap[:, idx] < est_gap[:, idx] - self.assoc[:, idx]))
            if "v2x_fresh" in model.inputs:
                out["v2x_fresh"] = fresh
            if "leader_accel_mps2" in model.inputs:
                out["leader_accel_mps2"] = np.where(fresh, est_accel_d[:, idx], math.nan)
        return out

    def _kernel_args(self, b_int: np.ndarray) -> dict:
        """The constant arguments of ``kernels.step`` (layout, parameters, pre-drawn noise)."""
        from testbed.engines import kernels  # noqa: PLC0415
        R, V, nd = self.R, self.V, len(self.driven)
        pos_in = lambda sub: np.array([sub.index(c) if c in sub else -1 for c in self.driven], dtype=np.intp)
        none2 = np.zeros((R, 0))
        ns = len(self.sens)
        noisy = self.noisy_gap or self.noisy_speed
        # per driven vehicle: its model's code, its parameter columns (P: as wide as this batch's
        # models need), its memory (M, from the model's initial memory); per model code its bound
        # codes (-> BOUND_NAMES) and its internals' rows of b_int
        present = [kernels.model_code(model) for model, *_ in self.controllers]
        P = np.zeros((R, nd, max([len(kernels.FIELDS[code]) for code in present], default=1)))
        M = np.zeros((R, nd, kernels.N_MEMORY))
        model_of_d = np.full(nd, -1, dtype=np.intp)
        codes = np.zeros((len(kernels.FIELDS), max(len(m.bounds) for m in registry.models())), np.int8)
        pos_in_d = {c: i for i, c in enumerate(self.driven)}
        for code, (model, cols, params, mcodes) in zip(present, self.controllers):
            idx = [pos_in_d[c] for c in cols]
            model_of_d[idx] = code
            codes[code, :len(mcodes)] = mcodes
            for j, col in enumerate(kernels.columns(code, params, self.dt)):
                P[:, idx, j] = np.broadcast_to(np.asarray(col, dtype=float), (R, len(cols)))
            for j, value in enumerate(model.initial_memory()):
                M[:, idx, j] = value
        ints = np.zeros((len(kernels.INTERNALS), max(map(len, kernels.INTERNALS.values()))), np.intp)
        for code, keys in kernels.INTERNALS.items():
            ints[code, :len(keys)] = [INTERNAL_KEYS.index(key) for key in keys]
        if self.use_v2x:
            inbound = [[l for l, b in enumerate(self.rx) if b == c] for c in self.recv]
            width = max(1, max(len(x) for x in inbound))
            inb = np.array([x + [-1] * (width - len(x)) for x in inbound], dtype=np.intp)
            mode = np.where(self.l_none, 0, np.where(self.l_accel, 2, 1)).astype(np.int8)
            v2x = dict(times_ext=self.times_ext, l_timeout_eps=self.l_timeout_eps, l_range=self.l_range,
                       l_mode=mode, l_length=np.ascontiguousarray(self.l_length, dtype=float),
                       recv=np.asarray(self.recv, np.intp), inbound=inb)
        else:
            v2x = dict(times_ext=np.array([-math.inf]), l_timeout_eps=none2, l_range=none2,
                       l_mode=np.zeros((R, 0), np.int8), l_length=none2, recv=np.zeros(0, np.intp),
                       inbound=np.zeros((0, 1), np.intp))
        return dict(
            n=self.n, dt=self.dt, integration={"ballistic": 0, "euler": 1}.get(self.integration, 2), two=2.0,
            length=np.ascontiguousarray(self.length), eq_len=(self.length == self.length[:, :1]).all(axis=1),
            b_int=b_int, rec=self.record_internals,
            sens_of_d=pos_in(self.sens), sens_range=self.sens_range if ns else none2,
            gap_std=self.gap_std if ns else none2, speed_std=self.speed_std if ns else none2,
            noise=self.noise if noisy else np.zeros((1, 1, 1, 2)),
            noisy_gap=self.noisy_gap, noisy_speed=self.noisy_speed, use_v2x=self.use_v2x,
            tx=np.asarray(self.tx, np.intp), rx=np.asarray(self.rx, np.intp), recv_of_d=pos_in(self.recv), **v2x,
            driven=np.asarray(self.driven, np.intp), policy=np.ascontiguousarray(self.policy, np.intp),
            assoc=np.ascontiguousarray(self.assoc), cap=self.cap, free_gap=self.free_gap,
            model_of_d=model_of_d, P=P, codes=codes, ints=ints, M=M,
            scripted=np.asarray(self.scripted, np.intp),
            script_speed=(np.stack([self.script_speed[c] for c in self.scripted]) if self.scripted
                          else np.zeros((0, R, self.n + 1))))

    def run(self) -> list[RunResult]:
        started = time.perf_counter()
        R, V, n, dt = self.R, self.V, self.n, self.dt
        n1 = n + 1
        chan = (ChannelArrays(self.scenarios, self.links, n, dt, self.tx, self.rx, self.times)
                if self.links else None)
        pos = self._per_vehicle(lambda v: v.initial_position_m)
        spd = self._per_vehicle(lambda v: v.initial_speed_mps)
        acc = np.zeros((R, V))
        B = min(BLOCK, n1)
        lead_t = np.int16 if V < 32000 else np.int32
        fl = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")
        out = {key: _trace_array((R, V, n1)) for key in fl}
        buf = {key: np.empty((B, R, V)) for key in fl}
        out["leader"], buf["leader"] = _trace_array((R, V, n1), lead_t), np.empty((B, R, V), lead_t)
        out["source"], buf["source"] = _trace_array((R, V, n1), np.int8), np.full((B, R, V), SCRIPT, np.int8)
        out["bound"], buf["bound"] = _trace_array((R, V, n1), np.int8), np.full((B, R, V), B_SCRIPT, np.int8)
        if self.record_internals:  # one (internals, R, V, steps) array, each internal's traces a view
            self.internals = _trace_array((len(INTERNAL_KEYS), R, V, n1))
            for i, key in enumerate(INTERNAL_KEYS):
                out["int:" + key] = self.internals[i]
                buf["int:" + key] = np.full((B, R, V), math.nan)
        b_pos, b_spd, b_acc, b_gap, b_lspd = (buf[key] for key in fl)
        b_lead, b_src, b_bound = buf["leader"], buf["source"], buf["bound"]
        b_int = {key: buf["int:" + key] for key in INTERNAL_KEYS} if self.record_internals else {}
        d_ix = _ix(self.driven)
        nd = len(self.driven)
        pos_in_d = {c: i for i, c in enumerate(self.driven)}
        sens_ix = _ix(self.sens)
        sens_d = _ix([pos_in_d[c] for c in self.sens])
        recv_d = _ix([pos_in_d[c] for c in self.recv])
        sens_all = self.sens == self.driven
        recv_all = self.recv == self.driven
        ctrl = [(_ix(cols), _ix([pos_in_d[c] for c in cols]), model.step_arrays, params, codes, model)
                for model, cols, params, codes in self.controllers]
        # the memory of each extended model's vehicles (registry: ControllerModel.memory), (R, cols)
        memory = {model.name: tuple(np.full((R, len(cols)), v) for v in model.initial_memory())
                  for model, cols, _, _ in self.controllers if model.extended}
        est_accel_d = np.full((R, nd), math.nan) if self.need_leader_accel else None
        use_v2x = chan is not None and self.use_v2x
        if use_v2x:
            ring = np.empty((self.ring_depth, 3, R, V))
            self.gbuf = np.full(R * len(self.links) + 1, math.inf)
        apad = np.full((R, V + 1), math.nan)  # a = position - length; column V: no vehicle
        spad = np.full((R, V + 1), math.nan)
        off = (np.arange(R) * (V + 1))[:, None]
        offv2 = (np.arange(R) * V)[:, None]
        rows = np.arange(R)[:, None]
        lead = np.empty((R, V), dtype=np.intp)
        times = self.times.tolist()
        length = self.length
        if self.kernel:
            self._run_kernel(chan, pos, spd, acc, buf, out, ring if use_v2x else np.zeros((1, 3, 1, 1)))
            wall = (time.perf_counter() - started) / R
            return self._results(chan, out, wall)
        for k in range(n1):
            t = times[k]
            kb = k % B
            b_pos[kb], b_spd[kb] = pos, spd
            if use_v2x:
                slot = ring[k & (self.ring_depth - 1)]
                slot[0], slot[1], slot[2] = pos, spd, acc
            # the true leader: the next vehicle in the stable order of positions
            order = np.argsort(pos, axis=1, kind="stable")
            if chan is not None:
                ends = np.take(pos, order[:, ::max(1, V - 1)] + offv2)  # NaN sorts last
                chan.send(k, t, pos, ends[:, -1] - ends[:, 0])
                store = chan.deliver(k)
            lead[rows, order[:, :-1]] = order[:, 1:]
            lead[rows[:, 0], order[:, -1]] = V
            b_lead[kb] = lead
            np.subtract(pos, length, out=apad[:, :V])
            spad[:, :V] = spd
            flat = lead + off
            gap = b_gap[kb]
            np.take(apad, flat, out=gap)
            gap -= pos
            lspd = b_lspd[kb]
            np.take(spad, flat, out=lspd)
            nxt = np.empty((R, V))
            for c in self.scripted:
                nxt[:, c] = self.script_speed[c][:, k]
            if nd:
                with np.errstate(invalid="ignore"):
                    if self.sens:
                        if self.eq_len:
                            s_lead, s_gap = sense_arrays(pos, length, order, true_lead=lead, true_gap=gap,
                                                         equal_lengths=True)
                        else:
                            s_lead, s_gap = sense_arrays(pos, length, order)
                        sl = np.ascontiguousarray(s_lead[:, sens_ix])
                        if s_lead is lead:
                            sg, ss = np.ascontiguousarray(gap[:, sens_ix]), np.ascontiguousarray(lspd[:, sens_ix])
                        else:
                            sg = np.ascontiguousarray(s_gap[:, sens_ix])
                            ss = np.take(spad, sl + off)
                        detected = (sl < V) & ~(sg > self.sens_range)
                        if self.noisy_gap:
                            sg = sg + self.gap_std * self.noise[k, :, :, 0]
                        if self.noisy_speed:
                            ss = ss + self.speed_std * self.noise[k, :, :, 1]
                        sensed, rd_gap, rd_spd = ((detected, sg, ss) if sens_all
                                                  else _in_columns((R, nd), sens_d, detected, sg, ss))
                    else:
                        sensed, rd_gap, rd_spd = _nothing((R, nd))
                    if use_v2x:
                        e_ok, e_gap, e_spd = self._v2x(t, store, pos, ring)
                        est_ok, est_gap, est_spd = ((e_ok, e_gap, e_spd) if recv_all
                                                    else _in_columns((R, nd), recv_d, e_ok, e_gap, e_spd))
                        if self.need_leader_accel:
                            est_accel_d[:, recv_d] = self.est_accel
                    else:
                        est_ok, est_gap, est_spd = _nothing((R, nd))
                    s_fgap, l_speed, has, src = fuse_arrays(
                        sensed, rd_gap, rd_spd, est_ok, est_gap, est_spd, policy=self.policy,
                        assoc_tol_m=self.assoc, cap_m=self.cap, free_gap_m=self.free_gap,
                        any_sensor_first=self.any_sensor_first, any_min=self.any_min)
                b_src[kb][:, d_ix] = src
                for cols, idx, step, p, codes, model in ctrl:
                    if isinstance(idx, slice) and idx == slice(0, nd):  # every driven vehicle
                        fg, ls, hs = s_fgap, l_speed, has
                    else:
                        fg, ls, hs = s_fgap[:, idx], l_speed[:, idx], has[:, idx]
                    if model.extended:
                        extra = self._extra(model, idx, cols, acc, sensed, rd_gap, est_ok, est_gap, est_accel_d)
                        extra["memory"] = memory[model.name]
                        terms = step(np.ascontiguousarray(spd[:, cols]), fg, ls, hs, p, dt, extra)
                        memory[model.name] = terms["memory"]
                    else:
                        terms = step(np.ascontiguousarray(spd[:, cols]), fg, ls, hs, p, dt)
                    nxt[:, cols] = terms["speed_next_mps"]
                    b_bound[kb][:, cols] = codes[terms["bound"]]
                    for key, bk in b_int.items():
                        if key in terms:
                            bk[kb][:, cols] = terms[key]
            dec = b_acc[kb]
            np.subtract(nxt, spd, out=dec)
            dec /= dt
            if kb == B - 1 or k == n:
                k0 = k - kb
                for key, b in buf.items():
                    out[key][:, :, k0:k + 1] = b[:kb + 1].transpose(1, 2, 0)
            if k < n:
                if self.integration == "ballistic":
                    dx = 0.5 * (spd + nxt) * dt
                elif self.integration == "euler":
                    dx = spd * dt
                else:
                    dx = nxt * dt
                pos, acc, spd = pos + dx, dec.copy(), nxt
        wall = (time.perf_counter() - started) / R
        return self._results(chan, out, wall)

    def _run_kernel(self, chan, pos, spd, acc, buf, out, ring) -> None:
        """``run``'s step loop with the compiled kernel: per step the channel's send and deliver
        (numpy), then ``kernels.step`` for everything else; the trace buffers written out as in
        ``run``."""
        from testbed.engines import kernels  # noqa: PLC0415

        R, V, n = self.R, self.V, self.n
        B = len(buf["position_m"])
        keys = ["int:" + key for key in INTERNAL_KEYS]
        if self.record_internals:  # one (keys, B, R, V) array, the buffers views into it
            b_int = np.full((len(keys), B, R, V), math.nan)
            for i, key in enumerate(keys):
                buf[key] = b_int[i]
        else:
            b_int = np.zeros((1, 1, 1, 1))
        args = self._kernel_args(b_int)
        store = np.full(1, -1, dtype=np.intp)
        with np.errstate(invalid="ignore"):
            span = pos.max(axis=1) - pos.min(axis=1)
        times = self.times.tolist()
        orders = np.tile(np.arange(V, dtype=np.intp), (R, 1))
        step, flush, chunks = kernels.step, kernels.flush, 1  # threads: run_batch's sub-batches (_run_part)
        b = [buf[key] for key in ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps",
                                  "leader", "source", "bound")]
        a = args
        first = (a["n"], a["dt"], a["integration"], a["two"], pos, spd, acc, a["length"], a["eq_len"], span, orders,
                 chunks)
        middle = (*b, b_int, a["rec"], a["sens_of_d"], a["sens_range"], a["gap_std"], a["speed_std"], a["noise"],
                  a["noisy_gap"], a["noisy_speed"], a["use_v2x"])
        last = (ring, a["times_ext"], a["l_timeout_eps"], a["l_range"], a["l_mode"], a["l_length"], a["tx"],
                a["rx"], a["recv"], a["recv_of_d"], a["inbound"], a["driven"], a["policy"], a["assoc"], a["cap"],
                a["free_gap"], a["model_of_d"], a["P"], a["codes"], a["ints"], a["M"], a["scripted"],
                a["script_speed"])
        certain = _certain_channel(chan, n)
        if certain is not None:  # the whole loop compiled: no step returns to Python
            o = [out[key] for key in ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps",
                                      "leader", "source", "bound")]
            o_int = self.internals if self.record_internals else np.zeros((1, 1, 1, 1))
            kernels.run_steps(*certain, self.times, B, *o, o_int, *first, *middle,
                              store if chan is None else chan.store, *last)
            return
        for k in range(n + 1):
            t = times[k]
            kb = k % B
            if chan is not None:
                chan.send(k, t, pos, span)
                store = chan.deliver(k)
            step(k, t, *first, kb, *middle, store, *last)
            if kb == B - 1 or k == n:
                for key, bk in buf.items():
                    flush(bk, out[key], k - kb, kb + 1)

    def _results(self, chan, out, wall) -> list[RunResult]:
        R, L = self.R, len(self.links)
        ids = tuple(self.ids) + (None,)
        fl = ("position_m", "speed_mps", "accel_mps2", "gap_m", "leader_speed_mps")
        times = self.times.tolist()
        results = []
        for r in range(R):
            traces = {}
            for c, vid in enumerate(self.ids):
                series = {key: out[key][r, c] for key in fl}
                labels = {"leader": Labels(out["leader"][r, c], ids),
                          "source": Labels(out["source"][r, c], SOURCE_NAMES),
                          "bound": Labels(out["bound"][r, c], BOUND_NAMES)}
                internals = ({key: out["int:" + key][r, c] for key in INTERNAL_KEYS} if self.record_internals
                             else {key: [] for key in INTERNAL_KEYS})
                if self.lists:
                    series = {key: v.tolist() for key, v in series.items()}
                    labels = {key: v.tolist() for key, v in labels.items()}
                    internals = {key: (v.tolist() if isinstance(v, np.ndarray) else v)
                                 for key, v in internals.items()}
                traces[vid] = VehicleTrace(**series, **labels, internals=internals)
            s = self.scenarios[r]
            links = {(a, b): BatchLink(chan.models[r * L + l], a, b, chan, r * L + l)
                     for l, (a, b) in enumerate(self.links)}
            res = RunResult(s, MODE, list(times) if self.lists else times, traces, links, wall_s=wall)
            res.batch = BatchView(out, r, tuple(self.ids), SOURCE_NAMES)
            results.append(res)
        return results


def run_batch(scenarios: Sequence[Scenario], *, record_internals: bool = True, lists: bool = True,
              max_replicas: int | None = None, memory_bytes: int = MEMORY_BUDGET_BYTES,
              kernel: bool | None = None) -> list[RunResult]:
    """Run every scenario, stepping those of one layout together; results in the input order.

    The replicas of one layout go into as few array batches as ``memory_bytes`` (the working set
    of one batch, estimated per replica) and ``max_replicas`` (None: no other bound) allow, of
    equal sizes. ``record_internals=False`` leaves the controller internals out of the traces
    (``compute_metrics`` does not read them); ``lists=False`` keeps the numeric trace series as
    numpy arrays (views into one replica-major array) and ``leader`` / ``source`` / ``bound`` as
    ``Labels`` (read-only sequences of names) instead of lists (same values; ``compute_metrics``
    accepts both, and it saves the conversion). ``kernel``: step with the compiled kernel
    (``testbed.engines.kernels``, numba) where every controller has one, True (an error where it
    cannot), False (the numpy path); None: the ``TESTBED_BATCH_KERNEL`` environment variable
    ("0", "1"), else the kernel where it can run. Both give the same bits.
    """
    groups: dict[tuple, list[int]] = {}
    for s in scenarios:
        why = unbatchable(s)
        if why is not None:
            raise BatchError(f"scenario {s.name!r}: the batch engine does not step {why}: "
                             "run it with the inprocess engine")
    specs = [vehicle_specs(s) for s in scenarios]  # once per scenario: the layout and the batch read them
    for i, s in enumerate(scenarios):
        groups.setdefault(layout_key(s, specs[i]), []).append(i)
    out: list[RunResult | None] = [None] * len(scenarios)
    for idx in groups.values():
        per = _replica_bytes(scenarios[idx[0]], record_internals, specs[idx[0]])
        size = max(1, memory_bytes // max(1, per))
        if max_replicas is not None:
            size = min(size, max_replicas)
        parts = -(-len(idx) // size)
        size = -(-len(idx) // parts)
        for start in range(0, len(idx), size):
            part = idx[start:start + size]
            with _no_gc():
                for i, res in zip(part, _run_part([scenarios[i] for i in part], record_internals, lists, kernel,
                                                  [specs[i] for i in part])):
                    out[i] = res
    return out  # type: ignore[return-value]


def _certain_channel(chan: ChannelArrays | None, n: int) -> tuple | None:
    """The channel arguments of ``kernels.run_steps`` (chan_on, outcome, schedule, range_m,
    range_min, due steps per latency group and send step, each slot's group) where ``chan`` needs
    no draw while it runs: no drop model that can lose a packet (every PDR 1, no explicit
    Gilbert-Elliott), every latency constant, no outage (only the range decides, from the
    positions). None where it draws (the engine then calls ``send`` / ``deliver`` per step)."""
    if chan is None:
        z = np.zeros((1, 1))
        return (False, z.astype(np.int8), z.astype(np.int16), np.zeros(1), np.zeros(1), z.astype(np.int64),
                np.zeros(1, np.intp))
    if chan.groups or chan.seq_slots.size or chan.has_outages:
        return None
    due = np.zeros((max(1, len(chan.const_groups)), n + 1), np.int64)
    slot_group = np.zeros(chan.N, np.intp)
    for g, (slots, due_steps) in enumerate(chan.const_groups):
        due[g] = due_steps
        slot_group[slice(None) if slots is None else slots] = g
    if not slot_group.any():  # one latency for every slot: the kernel fills a row per step
        slot_group = slot_group[:0]
    return True, chan.outcome, chan.schedule, chan.range_m, chan.range_min, due, slot_group


def _run_part(scenarios: list[Scenario], record_internals: bool, lists: bool, kernel: bool | None,
              specs: list | None = None) -> list[RunResult]:
    """One batch's replicas. On ``TESTBED_BATCH_THREADS`` = T > 1 threads (``kernels.threads``;
    not for ``kernel=False``): T sub-batches of consecutive replicas, each built and stepped in a
    thread of its own, with no barrier between them: the kernel and its write-out release the GIL
    (``nogil``), the channel's numpy and the set-up run under it, interleaved with the other
    threads' kernels. The replicas are independent (every draw per replica, every array row per
    replica), so the results are the same bytes for any split, as for run_batch's own batches. (A
    fork-join of numba threads per step, the former ``step_threads``, waited at every one of its
    2,001 barriers for the slower thread: on a loaded machine 23 s of step for 3 s serial.)"""
    workers = 1
    if kernel is not False and len(scenarios) > 1:
        from testbed.engines import kernels  # noqa: PLC0415 - numba's import: only where it runs
        workers = min(kernels.threads(), len(scenarios))
    if workers == 1:
        return _Batch(scenarios, record_internals, lists, kernel, specs).run()
    from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

    R = len(scenarios)
    parts = min(R, workers * SUB_BATCHES_PER_THREAD)
    cuts = [(w * R // parts, (w + 1) * R // parts) for w in range(parts)]
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="batch") as pool:
        futures = [pool.submit(lambda a=a, b=b: _Batch(scenarios[a:b], record_internals, lists, kernel,
                                                       None if specs is None else specs[a:b]).run())
                   for a, b in cuts]
        return [res for f in futures for res in f.result()]


@contextlib.contextmanager
def _no_gc():
    """Python's cyclic garbage collector off while a batch runs: a batch makes tens of thousands of
    acyclic objects (traces, links, results) and each collection of the older generations walks
    every object of the process (the scenarios of a sweep): 0.2-1.5 s of 1,000 paper-platoons."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()
