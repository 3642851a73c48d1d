"""The channel sharded by receiver region: which shard decides which receiver's links (pure, no I/O).

A lane is cut at ``n - 1`` boundaries ``b_1 < ... < b_{n-1}`` (metres along the lane) into the
intervals ``[-inf, b_1), [b_1, b_2), ..., [b_{n-1}, inf)``; shard i owns the receivers whose
position at the start of the run is in interval i, and decides only their links (every sender's
link *to* them) and their sensor readings. Each link keeps its own seeded streams
(``channel.seeding.rng_for(seed, purpose, sender, receiver)``), each sensor its vehicle's, so a
link's fates and due times do not depend on which shard decides it.

The ownership is fixed at the start of the run: a receiver that later drives across a boundary
stays with its shard (``crossed``: the shard counts and reports it). Its numbers stay right as long
as every shard takes in every sender (the halo of this first version is every sender); migrating a
receiver with its links' stream state to the shard of its new region is not built.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

MAX_SHARDS = 64


def even_boundaries_m(positions_m: list[float], n_shards: int) -> tuple[float, ...]:
    """The ``n_shards - 1`` boundaries that split ``positions_m`` (the receivers at the start) as
    evenly as possible: shard i gets ``round((i+1) N / n) - round(i N / n)`` of the N receivers,
    in position order, each boundary halfway between the last of one shard and the first of the next.
    ValueError if ``n_shards`` is not in 1..min(N, MAX_SHARDS) or a position is not finite."""
    xs = sorted(float(x) for x in positions_m)
    if not all(math.isfinite(x) for x in xs):
        raise ValueError("every position must be finite")
    check_count(n_shards, len(xs))
    cuts = [round(i * len(xs) / n_shards) for i in range(1, n_shards)]
    bounds = tuple(0.5 * (xs[c - 1] + xs[c]) for c in cuts)
    if any(b <= a for a, b in zip(bounds, bounds[1:])) or any(xs[c - 1] == xs[c] for c in cuts):
        raise ValueError("receivers at the same position cannot be split between shards")
    return bounds


def check_count(n_shards: int, n_receivers: int) -> None:
    """ValueError unless ``n_shards`` is in 1..min(n_receivers, MAX_SHARDS)."""
    top = min(n_receivers, MAX_SHARDS)
    if isinstance(n_shards, bool) or not isinstance(n_shards, int) or not 1 <= n_shards <= top:
        raise ValueError(f"shards must be an integer in 1..{top} (at most one shard per receiver, at most "
                         f"{MAX_SHARDS}), got {n_shards!r}")


def check_boundaries(bounds_m: tuple[float, ...], n_shards: int) -> None:
    """ValueError unless ``bounds_m`` are ``n_shards - 1`` finite, strictly increasing numbers."""
    if len(bounds_m) != n_shards - 1:
        raise ValueError(f"{n_shards} shards need {n_shards - 1} boundaries, got {len(bounds_m)}")
    if not all(math.isfinite(b) for b in bounds_m):
        raise ValueError(f"every boundary must be finite, got {list(bounds_m)}")
    if any(b <= a for a, b in zip(bounds_m, bounds_m[1:])):
        raise ValueError(f"the boundaries must be strictly increasing, got {list(bounds_m)}")


def shard_of(position_m: float, bounds_m: tuple[float, ...]) -> int:
    """The shard whose interval holds ``position_m`` (a position on a boundary: the shard ahead)."""
    return bisect.bisect_right(bounds_m, position_m)


@dataclass(frozen=True)
class Partition:
    """The receivers of a run split over ``n_shards``: ``bounds_m`` and, per shard, its receivers
    in the order given (the scenario's)."""

    n_shards: int
    bounds_m: tuple[float, ...]
    owned: tuple[tuple[str, ...], ...]  # per shard, its receivers

    def owner(self, receiver: str) -> int:
        for i, ids in enumerate(self.owned):
            if receiver in ids:
                return i
        raise KeyError(receiver)

    def interval_m(self, shard: int) -> tuple[float, float]:
        """Shard ``shard``'s interval [lo, hi) (-inf / inf at the ends)."""
        lo = -math.inf if shard == 0 else self.bounds_m[shard - 1]
        hi = math.inf if shard == self.n_shards - 1 else self.bounds_m[shard]
        return lo, hi


def partition(ids: list[str], positions_m: list[float], n_shards: int,
              bounds_m: tuple[float, ...] | None = None) -> Partition:
    """Split the receivers ``ids`` (at ``positions_m`` at the start) over ``n_shards`` by region:
    at ``bounds_m`` if given, else at ``even_boundaries_m``. ValueError on a bad count, bad
    boundaries, or a shard left without a receiver."""
    if len(ids) != len(positions_m):
        raise ValueError("one position per receiver")
    check_count(n_shards, len(ids))
    if bounds_m is None:
        bounds_m = even_boundaries_m(positions_m, n_shards)
    else:
        bounds_m = tuple(float(b) for b in bounds_m)
        check_boundaries(bounds_m, n_shards)
    owned: list[list[str]] = [[] for _ in range(n_shards)]
    for vid, x in zip(ids, positions_m):
        owned[shard_of(x, bounds_m)].append(vid)
    empty = [i for i, got in enumerate(owned) if not got]
    if empty:
        raise ValueError(f"shard(s) {empty} would own no receiver at the start with boundaries {list(bounds_m)} m")
    return Partition(n_shards, bounds_m, tuple(tuple(got) for got in owned))
