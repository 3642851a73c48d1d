"""Deterministic random generators, one per (scenario seed, purpose, names...).

The determinism contract (docs/channel.md, "Randomness and the determinism contract"): every
random draw comes from a generator seeded from (scenario seed, purpose, sender, receiver) with
``numpy.random.SeedSequence``, never from process start order or wall time. Names are hashed to
fixed-length words, so ``("ab", "c")`` and ``("a", "bc")`` never collide, and adding a vehicle
never changes another link's stream.
"""

from __future__ import annotations

import hashlib
from enum import StrEnum

import numpy as np

_WORDS_PER_NAME = 4


class Purpose(StrEnum):
    """The purposes of the engines' random streams (``rng_for(seed, Purpose.SENSOR, id)``).

    Each string is hashed into its stream's seed: renaming one changes every draw of that stream
    in every engine (tests/fingerprints.json), so the strings are fixed here, once.
    """

    LINK_LOSS = "link-loss"  # per link (sender, receiver): the drop model's uniforms
    LINK_LATENCY = "link-latency"  # per link (sender, receiver): one latency per delivered packet
    SENSOR = "sensor"  # per vehicle: the sensor's noise, two normals per step
    SENSOR_TAKEOVER = "sensor-takeover"  # per vehicle: the coordinator's sensor emulation after a loss
    ATTACK = "attack"  # per attacker: the random lies (vehicles/attacks.py), one uniform per active random attack per step


def name_words(name: str) -> tuple[int, ...]:
    digest = hashlib.sha256(name.encode("utf-8")).digest()
    return tuple(
        int.from_bytes(digest[4 * i : 4 * i + 4], "little") for i in range(_WORDS_PER_NAME)
    )


def seed_sequence(seed: int, purpose: str, *names: str) -> np.random.SeedSequence:
    """The SeedSequence for one purpose (e.g. ``"link"``) and its names (e.g. sender, receiver)."""
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    key: tuple[int, ...] = name_words(purpose)
    for name in names:
        key += name_words(name)
    return np.random.SeedSequence(entropy=seed, spawn_key=key)


def rng_for(seed: int, purpose: str, *names: str) -> np.random.Generator:
    """A PCG64 generator that depends only on ``seed``, ``purpose`` and ``names``."""
    return np.random.Generator(np.random.PCG64(seed_sequence(seed, purpose, *names)))
