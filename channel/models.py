"""Configuration types of the V2X channel model (one directed link, sender -> receiver).

Every type here is a frozen, validated ``pydantic`` dataclass with keyword-only fields. Units are in
the field names: ``_s`` seconds, ``_m`` metres, ``_per_m`` per metre. A bad value raises
``pydantic.ValidationError`` whose error ``loc`` names the field, e.g. ``("latency", "normal",
"mean_s")`` for ``LinkModel(latency={"kind": "normal", "mean_s": -1, "std_s": 0})`` (pydantic puts
the discriminator tag between the field and the sub-field). Cross-field checks are field validators
wherever possible, so their ``loc`` names the field too; the "exactly one of ..." checks are model
validators whose message names the fields.

Non-finite numbers (``inf``, ``nan``) are rejected everywhere; use a large finite number for an
"unlimited" range or an outage that lasts until the end of the run.

The exact definitions, the order in which a link applies them and what consumes random draws are in
``docs/channel.md``; the runtime is ``channel.link.Link``. This module does no I/O except reading
the CSV of ``LatencyEmpirical(file=...)`` once, at validation time.
"""

from __future__ import annotations

import csv
import math
import os
from typing import Annotated, Literal, Optional, Union

import numpy as np
from pydantic import ConfigDict, Field, ValidationInfo, field_validator, model_validator
from pydantic.dataclasses import dataclass

__all__ = [
    "DropsBernoulli",
    "DropsEmpirical",
    "DropsGilbertElliott",
    "DropsModel",
    "LatencyConstant",
    "LatencyEmpirical",
    "LatencyGamma",
    "LatencyLognormal",
    "LatencyModel",
    "LatencyNormal",
    "LatencyUniform",
    "LinkModel",
    "PdrConstant",
    "PdrLogistic",
    "PdrModel",
    "PdrTable",
    "draw_latency_s",
    "empirical_burst_start_prob",
    "empirical_mean_burst_len",
    "gamma_shape_scale",
    "ge_transition_probs",
    "latency_sampler",
    "latency_sequence",
    "lognormal_mu_sigma",
    "pdr_at",
    "pdr_function",
]

_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)


def _config_dataclass(cls):
    return dataclass(frozen=True, config=_CONFIG, kw_only=True)(cls)


Probability = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Positive = Annotated[float, Field(gt=0.0)]

# --------------------------------------------------------------------------------------------------
# Packet-delivery ratio (PDR) as a function of the sender-receiver distance
# --------------------------------------------------------------------------------------------------


@_config_dataclass
class PdrConstant:
    """PDR independent of distance: ``pdr(d) = value`` (probability in [0, 1])."""

    kind: Literal["constant"] = "constant"
    value: Probability = 1.0


@_config_dataclass
class PdrTable:
    """PDR from a table of (distance, PDR) points, e.g. digitised from a measurement campaign.

    ``distance_m`` (metres, >= 0, strictly increasing) and ``pdr`` (probabilities in [0, 1]) have the
    same length >= 1. ``pdr(d)`` interpolates linearly between the points and is clamped at the ends:
    ``pdr(d) = pdr[0]`` for ``d <= distance_m[0]`` and ``pdr[-1]`` for ``d >= distance_m[-1]``.
    """

    kind: Literal["table"] = "table"
    distance_m: tuple[NonNegative, ...]
    pdr: tuple[Probability, ...]

    @field_validator("distance_m")
    @classmethod
    def _check_distance(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if len(v) < 1:
            raise ValueError("distance_m: needs at least one point")
        if any(b <= a for a, b in zip(v, v[1:])):
            raise ValueError("distance_m: must be strictly increasing")
        return v

    @field_validator("pdr")
    @classmethod
    def _check_pdr(cls, v: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        distance = info.data.get("distance_m")
        if distance is not None and len(v) != len(distance):
            raise ValueError(
                f"pdr: must have the same length as distance_m ({len(distance)}), got {len(v)}"
            )
        return v


@_config_dataclass
class PdrLogistic:
    """Logistic PDR curve: ``pdr(d) = max_pdr / (1 + exp(slope_per_m * (d - d50_m)))``.

    ``d50_m`` (metres, > 0) is where the PDR is half of ``max_pdr``; ``slope_per_m`` (1/metre, > 0)
    sets how sharp the fall is (the PDR drops from 73 % to 27 % of ``max_pdr`` over ``2 / slope_per_m``
    metres); ``max_pdr`` in (0, 1] is the PDR limit at short range (the curve gives
    ``max_pdr / (1 + exp(-slope_per_m * d50_m))`` at d = 0).
    """

    kind: Literal["logistic"] = "logistic"
    d50_m: Positive
    slope_per_m: Positive
    max_pdr: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0


PdrModel = Annotated[Union[PdrConstant, PdrTable, PdrLogistic], Field(discriminator="kind")]


def _pdr_table_fn(model: PdrTable):
    xs = tuple(float(x) for x in model.distance_m)
    ys = tuple(float(y) for y in model.pdr)
    if len(xs) == 1:
        value = ys[0]
        return lambda d: value
    from bisect import bisect_right

    x_first, x_last, y_first, y_last = xs[0], xs[-1], ys[0], ys[-1]

    def pdr(d: float) -> float:
        if d <= x_first:
            return y_first
        if d >= x_last:
            return y_last
        i = bisect_right(xs, d)
        x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
        return y0 + (y1 - y0) * (d - x0) / (x1 - x0)

    return pdr


def _pdr_logistic_fn(model: PdrLogistic):
    d50, slope, top = float(model.d50_m), float(model.slope_per_m), float(model.max_pdr)
    exp = math.exp

    def pdr(d: float) -> float:
        x = slope * (d - d50)
        if x > 700.0:  # exp would overflow; the PDR is below 1e-304 here
            return 0.0
        return top / (1.0 + exp(x))

    return pdr


def pdr_function(model: PdrConstant | PdrTable | PdrLogistic):
    """A fast ``distance_m -> pdr`` callable for ``model`` (what ``Link`` calls per packet)."""
    if isinstance(model, PdrConstant):
        value = float(model.value)
        return lambda d: value
    if isinstance(model, PdrTable):
        return _pdr_table_fn(model)
    if isinstance(model, PdrLogistic):
        return _pdr_logistic_fn(model)
    raise TypeError(f"not a PDR model: {model!r}")


def pdr_at(model: PdrConstant | PdrTable | PdrLogistic, distance_m: float) -> float:
    """The packet-delivery probability of ``model`` at sender-receiver distance ``distance_m`` (m)."""
    return float(pdr_function(model)(float(distance_m)))


# --------------------------------------------------------------------------------------------------
# Consecutive-drop (burst) models
# --------------------------------------------------------------------------------------------------


@_config_dataclass
class DropsBernoulli:
    """Independent losses: each in-range packet is lost with probability ``1 - pdr(d)``."""

    kind: Literal["bernoulli"] = "bernoulli"


@_config_dataclass
class DropsGilbertElliott:
    """Two-state (Good/Bad) Markov loss model, stepped once per in-range, non-outage packet.

    Give exactly one of two parametrisations:

    (a) ``mean_burst_len`` (packets, >= 1): Good loses nothing, Bad loses everything,
        ``r = P(Bad->Good) = 1 / mean_burst_len`` and ``p = P(Good->Bad) = r * (1 - pdr) / pdr``
        with the link's ``pdr(d)`` at the packet's distance, so the stationary loss ``p / (p + r)``
        equals ``1 - pdr``. If ``p > 1`` that combination is infeasible: with a ``PdrConstant`` the
        ``LinkModel`` is rejected; with a distance-dependent PDR, ``p`` is clamped to 1 at run time
        (the realised loss there is then ``1 / (1 + r)``, less than ``1 - pdr``).
    (b) explicit ``p_good_to_bad`` and ``p_bad_to_good`` (probabilities in (0, 1]) with per-state
        loss probabilities ``loss_good`` (default 0) and ``loss_bad`` (default 1). The link's PDR
        model is then ignored.

    Per packet the state transition is drawn first, then the loss in the new state. With
    ``loss_good = 0, loss_bad = 1``: stationary loss ``p / (p + r)``, mean burst length ``1 / r``.
    The chain starts in Good.
    """

    kind: Literal["gilbert_elliott"] = "gilbert_elliott"
    mean_burst_len: Optional[Annotated[float, Field(ge=1.0)]] = None
    p_good_to_bad: Optional[Annotated[float, Field(gt=0.0, le=1.0)]] = None
    p_bad_to_good: Optional[Annotated[float, Field(gt=0.0, le=1.0)]] = None
    loss_good: Probability = 0.0
    loss_bad: Probability = 1.0

    @model_validator(mode="after")
    def _exactly_one_parametrisation(self) -> "DropsGilbertElliott":
        explicit = {
            "p_good_to_bad": self.p_good_to_bad,
            "p_bad_to_good": self.p_bad_to_good,
        }
        if self.mean_burst_len is not None:
            given = [k for k, v in explicit.items() if v is not None]
            given += [k for k, v, d in (("loss_good", self.loss_good, 0.0),
                                        ("loss_bad", self.loss_bad, 1.0)) if v != d]
            if given:
                raise ValueError(
                    "mean_burst_len: give either mean_burst_len or "
                    "(p_good_to_bad, p_bad_to_good[, loss_good, loss_bad]), not both; "
                    f"also given: {', '.join(given)}"
                )
            return self
        missing = [k for k, v in explicit.items() if v is None]
        if len(missing) == 2:
            raise ValueError(
                "mean_burst_len: give either mean_burst_len or both p_good_to_bad and p_bad_to_good"
            )
        if missing:
            raise ValueError(f"{missing[0]}: required with the explicit parametrisation")
        return self

    @property
    def explicit(self) -> bool:
        """True for parametrisation (b) (explicit transition probabilities)."""
        return self.mean_burst_len is None


@_config_dataclass
class DropsEmpirical:
    """Consecutive-drop lengths from a measured distribution.

    ``burst_len`` (packets, integers >= 1, strictly increasing) with probabilities ``prob`` (>= 0,
    summing to 1 within 1e-9), same length >= 1. After a burst ends the next in-range packet is
    delivered; each further packet starts a burst with probability
    ``q = (1 - pdr) / (mean_burst * pdr)`` (``mean_burst = sum(burst_len * prob)``), so runs of
    deliveries are geometric and the long-run PDR equals ``pdr(d)``. A burst draws its length ``L``
    from the table and drops that packet and the next ``L - 1`` in-range packets. ``q > 1`` is
    infeasible: rejected for a ``PdrConstant`` PDR, clamped to 1 at run time otherwise.
    """

    kind: Literal["empirical"] = "empirical"
    burst_len: tuple[Annotated[int, Field(ge=1)], ...]
    prob: tuple[Annotated[float, Field(ge=0.0)], ...]

    @field_validator("burst_len")
    @classmethod
    def _check_burst_len(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if len(v) < 1:
            raise ValueError("burst_len: needs at least one entry")
        if any(b <= a for a, b in zip(v, v[1:])):
            raise ValueError("burst_len: must be strictly increasing")
        return v

    @field_validator("prob")
    @classmethod
    def _check_prob(cls, v: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        lengths = info.data.get("burst_len")
        if lengths is not None and len(v) != len(lengths):
            raise ValueError(
                f"prob: must have the same length as burst_len ({len(lengths)}), got {len(v)}"
            )
        if abs(math.fsum(v) - 1.0) > 1e-9:
            raise ValueError(f"prob: must sum to 1 (within 1e-9), sums to {math.fsum(v)!r}")
        return v


DropsModel = Annotated[
    Union[DropsBernoulli, DropsGilbertElliott, DropsEmpirical], Field(discriminator="kind")
]


def ge_transition_probs(model: DropsGilbertElliott, pdr: float) -> tuple[float, float]:
    """``(p, r)`` = (P(Good->Bad), P(Bad->Good)) of ``model`` at PDR ``pdr``, before any clamping.

    For the explicit parametrisation ``pdr`` is ignored. For ``mean_burst_len`` ``p`` may exceed 1
    (``inf`` when ``pdr == 0``): that is the infeasible case.
    """
    if model.mean_burst_len is None:
        return float(model.p_good_to_bad), float(model.p_bad_to_good)
    r = 1.0 / float(model.mean_burst_len)
    if pdr <= 0.0:
        return math.inf, r
    return r * (1.0 - pdr) / pdr, r


def empirical_mean_burst_len(model: DropsEmpirical) -> float:
    """``sum(burst_len * prob)``: the mean burst length of the table (packets)."""
    return math.fsum(length * p for length, p in zip(model.burst_len, model.prob))


def empirical_burst_start_prob(model: DropsEmpirical, pdr: float) -> float:
    """``q = (1 - pdr) / (mean_burst * pdr)`` before clamping (``inf`` when ``pdr == 0``)."""
    if pdr <= 0.0:
        return math.inf
    return (1.0 - pdr) / (empirical_mean_burst_len(model) * pdr)


# --------------------------------------------------------------------------------------------------
# Latency distributions (seconds)
# --------------------------------------------------------------------------------------------------


@_config_dataclass
class LatencyConstant:
    """Fixed latency ``value_s`` (s, >= 0). The default 0.1 s is the paper's fixed 100 ms."""

    kind: Literal["constant"] = "constant"
    value_s: NonNegative = 0.1

    def sampler(self):
        value = float(self.value_s)
        return lambda rng: value

    def sequence(self, rng, count: int) -> np.ndarray:
        return np.full(count, float(self.value_s))


@_config_dataclass
class LatencyUniform:
    """Latency uniform on ``[low_s, high_s]`` (s, ``0 <= low_s <= high_s``)."""

    kind: Literal["uniform"] = "uniform"
    low_s: NonNegative
    high_s: NonNegative

    @field_validator("high_s")
    @classmethod
    def _check_high(cls, v: float, info: ValidationInfo) -> float:
        low = info.data.get("low_s")
        if low is not None and v < low:
            raise ValueError(f"high_s: must be >= low_s ({low})")
        return v

    def sampler(self):
        low, high = float(self.low_s), float(self.high_s)
        return lambda rng: float(rng.uniform(low, high))

    def sequence(self, rng, count: int) -> np.ndarray:
        return rng.uniform(float(self.low_s), float(self.high_s), count)


@_config_dataclass
class LatencyNormal:
    """Normal latency truncated at zero: ``N(mean_s, std_s^2)`` conditioned on being >= 0.

    Negative draws are redrawn (rejection), which gives the exact truncated normal, not a point
    mass at 0. ``mean_s`` (s, >= 0, so at least half of the draws are accepted) and ``std_s``
    (s, >= 0) are the parameters of the untruncated normal; the mean of the truncated distribution
    is larger than ``mean_s`` when ``std_s`` is not small compared with ``mean_s``.
    """

    kind: Literal["normal"] = "normal"
    mean_s: NonNegative
    std_s: NonNegative

    def sampler(self):
        mean, std = float(self.mean_s), float(self.std_s)

        def normal(rng) -> float:
            while True:
                x = rng.normal(mean, std)
                if x >= 0.0:
                    return float(x)

        return normal

    def sequence(self, rng, count: int) -> np.ndarray:
        mean, std = float(self.mean_s), float(self.std_s)
        kept = np.empty(0)
        while kept.size < count:  # the sampler rejects negatives, one normal per attempt
            draw = rng.normal(mean, std, max(64, 2 * (count - kept.size) + 16))
            kept = np.concatenate([kept, draw[draw >= 0.0]])
        return kept[:count]


@_config_dataclass
class LatencyLognormal:
    """Log-normal latency with mean ``mean_s`` (s, > 0) and standard deviation ``std_s`` (s, >= 0).

    ``sigma^2 = ln(1 + std_s^2 / mean_s^2)``, ``mu = ln(mean_s) - sigma^2 / 2``, latency
    ``= exp(mu + sigma * Z)`` with Z standard normal.
    """

    kind: Literal["lognormal"] = "lognormal"
    mean_s: Positive
    std_s: NonNegative

    def sampler(self):
        mu, sigma = lognormal_mu_sigma(self)
        return lambda rng: float(rng.lognormal(mu, sigma))

    def sequence(self, rng, count: int) -> np.ndarray:
        mu, sigma = lognormal_mu_sigma(self)
        return rng.lognormal(mu, sigma, count)


@_config_dataclass
class LatencyGamma:
    """Gamma latency with mean ``mean_s`` (s, > 0) and standard deviation ``std_s`` (s, > 0).

    ``shape = (mean_s / std_s)^2``, ``scale = std_s^2 / mean_s``.
    """

    kind: Literal["gamma"] = "gamma"
    mean_s: Positive
    std_s: Positive

    def sampler(self):
        shape, scale = gamma_shape_scale(self)
        return lambda rng: float(rng.gamma(shape, scale))

    def sequence(self, rng, count: int) -> np.ndarray:
        shape, scale = gamma_shape_scale(self)
        return rng.gamma(shape, scale, count)


_MISSING_CELLS = frozenset({"", "na", "nan", "null", "none"})

# (absolute path, mtime_ns, size) -> samples; lets the `file` field validator and the model
# validator share one read of the file.
_CSV_CACHE: dict[tuple[str, int, int], tuple[float, ...]] = {}


def _load_latency_csv(path: str) -> tuple[float, ...]:
    """The ``latency_s`` column of a CSV file with a header row, as a tuple of seconds.

    Blank / NA / NaN cells are skipped (e.g. packets that were lost in the measurement); any other
    cell must be a finite number >= 0. Raises ``ValueError`` starting with ``"file: "``.
    """
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ValueError(f"file: cannot read {path!r}: {exc.strerror or exc}") from None
    key = (os.path.abspath(path), st.st_mtime_ns, st.st_size)
    cached = _CSV_CACHE.get(key)
    if cached is not None:
        return cached
    samples: list[float] = []
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise ValueError(f"file: {path!r} is empty (expected a header row)")
            names = [h.strip() for h in header]
            if "latency_s" not in names:
                raise ValueError(f"file: {path!r} has no 'latency_s' column (header: {names})")
            col = names.index("latency_s")
            for row_no, row in enumerate(reader, start=2):
                if not row or col >= len(row):
                    continue
                cell = row[col].strip()
                if cell.lower() in _MISSING_CELLS:
                    continue
                try:
                    value = float(cell)
                except ValueError:
                    raise ValueError(
                        f"file: {path!r} line {row_no}: latency_s {cell!r} is not a number"
                    ) from None
                if not math.isfinite(value) or value < 0.0:
                    raise ValueError(
                        f"file: {path!r} line {row_no}: latency_s must be finite and >= 0, "
                        f"got {cell!r}"
                    )
                samples.append(value)
    except OSError as exc:
        raise ValueError(f"file: cannot read {path!r}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"file: {path!r} is not UTF-8 text: {exc.reason}") from None
    if not samples:
        raise ValueError(f"file: {path!r} has no latency_s samples")
    result = tuple(samples)
    if len(_CSV_CACHE) > 64:
        _CSV_CACHE.clear()
    _CSV_CACHE[key] = result
    return result


@_config_dataclass
class LatencyEmpirical:
    """Latency resampled uniformly (iid bootstrap) from measured samples (s).

    Give exactly one of ``file`` (a CSV with a header row and a ``latency_s`` column, in seconds;
    the path is used as given, so the scenario loader resolves relative paths before validation;
    blank/NA/NaN cells are skipped, other cells must be finite and >= 0) or ``samples_s`` (a
    non-empty tuple of seconds >= 0). The file is read once, at validation; the samples are kept on
    the instance (``.samples``).
    """

    kind: Literal["empirical"] = "empirical"
    file: Optional[str] = None
    samples_s: Optional[tuple[NonNegative, ...]] = None

    @field_validator("file")
    @classmethod
    def _check_file(cls, v: Optional[str]) -> Optional[str]:
        if v is not None:
            _load_latency_csv(v)
        return v

    @field_validator("samples_s")
    @classmethod
    def _check_samples(cls, v: Optional[tuple[float, ...]]) -> Optional[tuple[float, ...]]:
        if v is not None and len(v) == 0:
            raise ValueError("samples_s: needs at least one sample")
        return v

    @model_validator(mode="after")
    def _exactly_one_source(self) -> "LatencyEmpirical":
        if (self.file is None) == (self.samples_s is None):
            raise ValueError("file: give exactly one of file or samples_s")
        samples = self.samples_s if self.file is None else _load_latency_csv(self.file)
        arr = np.array(samples, dtype=float)
        arr.flags.writeable = False
        object.__setattr__(self, "_samples", arr)
        return self

    @property
    def samples(self) -> np.ndarray:
        """The samples (s) that draws resample from (a read-only float64 array)."""
        return self._samples  # type: ignore[attr-defined]

    def sampler(self):
        values = self.samples.tolist()
        size = len(values)
        return lambda rng: values[int(rng.integers(size))]

    def sequence(self, rng, count: int) -> np.ndarray:
        return self.samples[rng.integers(len(self.samples), size=count)].astype(float)


LatencyModel = Annotated[
    Union[LatencyConstant, LatencyUniform, LatencyNormal, LatencyLognormal, LatencyGamma,
          LatencyEmpirical],
    Field(discriminator="kind"),
]


def lognormal_mu_sigma(model: LatencyLognormal) -> tuple[float, float]:
    """``(mu, sigma)`` of the underlying normal for a log-normal with the model's mean and std."""
    mean, std = float(model.mean_s), float(model.std_s)
    sigma2 = math.log1p((std / mean) ** 2)
    return math.log(mean) - sigma2 / 2.0, math.sqrt(sigma2)


def gamma_shape_scale(model: LatencyGamma) -> tuple[float, float]:
    """``(shape, scale)`` of a gamma with the model's mean and std."""
    mean, std = float(model.mean_s), float(model.std_s)
    return (mean / std) ** 2, std * std / mean


_LATENCY_TYPES = (LatencyConstant, LatencyUniform, LatencyNormal, LatencyLognormal, LatencyGamma,
                  LatencyEmpirical)


def _latency(model):
    if not isinstance(model, _LATENCY_TYPES):
        raise TypeError(f"not a latency model: {model!r}")
    return model


def latency_sampler(model):
    """A callable ``f(rng) -> float`` drawing one latency (s) of ``model`` from ``rng``.

    What ``Link`` calls once per delivered packet (each model's ``sampler()``: the one dispatch on
    the latency kind). Draws consumed per call: constant none; uniform one ``rng.uniform``; normal
    one ``rng.normal`` per attempt until the value is >= 0; lognormal one ``rng.lognormal``; gamma
    one ``rng.gamma``; empirical one ``rng.integers``.
    """
    return _latency(model).sampler()


def latency_sequence(model, rng: np.random.Generator, count: int) -> np.ndarray:
    """The first ``count`` latencies (s) a ``Link`` with this model draws from a fresh ``rng``, in
    order, drawn vectorised (each model's ``sequence()``): the same numbers as ``count`` calls of
    ``latency_sampler(model)``. The truncated normal draws more normals than it keeps, so ``rng``
    is left in another state than after ``count`` scalar draws.
    """
    return _latency(model).sequence(rng, count)


def draw_latency_s(model, rng: np.random.Generator, n: Optional[int] = None):
    """Draw latencies (s) from ``model`` with ``rng``.

    ``n=None`` returns one Python float (the same draw ``Link`` makes); an integer ``n`` returns a
    float64 array of shape ``(n,)``: ``latency_sequence(model, rng, n)``.
    """
    if n is None:
        return latency_sampler(model)(rng)
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return latency_sequence(model, rng, n)


# --------------------------------------------------------------------------------------------------
# The whole link
# --------------------------------------------------------------------------------------------------


@_config_dataclass
class LinkModel:
    """Model of one directed V2X link. The defaults are the paper's ideal link.

    A packet offered to the link goes through, in order: the communication range (lost if the
    sender-receiver distance exceeds ``range_m``, metres, > 0), the outage windows ``outages_s``
    (``[start_s, end_s)`` intervals of generation time, seconds, ``0 <= start_s < end_s``, in which
    every packet is lost), the drop model ``drops`` using the PDR model ``pdr``, then the latency
    model ``latency``. With ``reorder=False`` deliveries keep the send order (a packet is held
    until the previous delivered packet has been delivered); with ``reorder=True`` each packet is
    delivered at its generation time plus its own latency.
    """

    range_m: Positive = 300.0
    pdr: PdrModel = PdrConstant()
    drops: DropsModel = DropsBernoulli()
    latency: LatencyModel = LatencyConstant()
    reorder: bool = False
    outages_s: tuple[tuple[NonNegative, NonNegative], ...] = ()

    @field_validator("drops")
    @classmethod
    def _check_feasible(cls, v, info: ValidationInfo):
        pdr = info.data.get("pdr")
        if not isinstance(pdr, PdrConstant):
            return v  # distance-dependent PDR: clamped at run time (see the drop model)
        value = float(pdr.value)
        if isinstance(v, DropsGilbertElliott) and v.mean_burst_len is not None:
            p, _ = ge_transition_probs(v, value)
            if p > 1.0:
                raise ValueError(
                    f"mean_burst_len: {v.mean_burst_len} is infeasible with pdr {value}: "
                    f"P(Good->Bad) = {p:.6g} > 1; needs mean_burst_len >= (1 - pdr) / pdr"
                    + (f" = {(1.0 - value) / value:.6g}" if value > 0 else " (pdr must be > 0)")
                )
        elif isinstance(v, DropsEmpirical):
            q = empirical_burst_start_prob(v, value)
            if q > 1.0:
                raise ValueError(
                    f"burst_len: table (mean burst {empirical_mean_burst_len(v):.6g}) is "
                    f"infeasible with pdr {value}: burst start probability {q:.6g} > 1; "
                    "needs mean burst >= (1 - pdr) / pdr"
                    + (f" = {(1.0 - value) / value:.6g}" if value > 0 else " (pdr must be > 0)")
                )
        return v

    @field_validator("outages_s")
    @classmethod
    def _check_outages(cls, v: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        for i, (start, end) in enumerate(v):
            if not start < end:
                raise ValueError(
                    f"outages_s: window {i} [{start}, {end}) must have start_s < end_s"
                )
        return v
