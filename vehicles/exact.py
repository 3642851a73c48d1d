"""Exact array twins of Python's scalar float operations, for the array forms of the models.

A model's array step (``vehicles.iadm.iadm_step_arrays``, ...) must give, element by element, the
same bits as its scalar step, so the batch engine reproduces the in-process engine exactly. numpy's
own versions of a few operations differ from Python's in the last bit or in ties:

* ``pymin`` / ``pymax``: Python's ``min(a, b)`` / ``max(a, b)`` (ties and NaN keep ``a``);
* ``tanh_exact``: ``math.tanh`` (numpy's SIMD tanh differs from the C library's): the C library's
  formula on numpy's ``expm1`` where a self-check shows it exact on this machine, else per element;
* ``pow_exact``: Python's ``x ** y`` (numpy turns ``x ** 2`` into ``x * x``); ``exp_exact``: ``math.exp``;
* ``filled``: read-only constant arrays made once per (shape, value, dtype).

Pure: numpy and math only.
"""

from __future__ import annotations

import functools
import math

from vehicles._numpy import np

def pymin(a, b):
    """Python's ``min(a, b)`` elementwise: ``b`` only if ``b < a`` (ties and NaN keep ``a``)."""
    return np.where(b < a, b, a)


def pymax(a, b):
    """Python's ``max(a, b)`` elementwise: ``b`` only if ``b > a``."""
    return np.where(b > a, b, a)


def _tanh_loop(x: np.ndarray) -> np.ndarray:
    return np.fromiter(map(math.tanh, x.ravel().tolist()), float, count=x.size).reshape(x.shape)


def tanh_formula(x: np.ndarray) -> np.ndarray:
    """The C library's ``tanh`` (fdlibm ``s_tanh.c``, as glibc has it) on numpy's ``expm1``:
    |x| < 2**-55: x (1 + x); |x| < 1: -t / (t + 2), t = expm1(-2|x|); |x| < 22: 1 - 2 / (t + 2),
    t = expm1(2|x|); else 1; the sign of x. Exact where numpy's ``expm1`` is the C library's."""
    with np.errstate(all="ignore"):
        ax = np.abs(x)
        big = ax >= 1.0
        t = np.expm1(np.where(big, 2.0 * ax, -2.0 * ax))
        t2 = t + 2.0
        z = np.where(big, 1.0 - 2.0 / t2, -t / t2)
        z = np.where(ax >= 22.0, 1.0, z)
        z = np.where(x < 0.0, -z, z)
        tiny = ax < 2.0**-55
        if tiny.any():
            z = np.where(tiny, x * (1.0 + x), z)
    return z


def _tanh_check_inputs() -> np.ndarray:
    rng = np.random.default_rng(20240611)
    x = np.concatenate([
        rng.standard_normal(40000) * 3.0, rng.uniform(-25.0, 25.0, 20000), rng.random(10000) * 1e-4,
        np.exp(rng.uniform(-60.0, 3.5, 20000)), -np.exp(rng.uniform(-60.0, 3.5, 5000)),
        [0.0, -0.0, 1.0, -1.0, 22.0, -22.0, 2.0**-55, 2.0**-56, np.inf, -np.inf, np.nan,
         np.nextafter(1.0, 0.0), np.nextafter(22.0, 0.0), 1e-300, 5e-324, 19.0, 19.1, 0.5493]])
    return x


@functools.lru_cache(maxsize=1)
def tanh_formula_is_exact() -> bool:
    """Whether ``tanh_formula`` reproduces ``math.tanh`` here (checked once on ~95,000 inputs
    spanning every branch; numpy's ``expm1`` is the C library's on most builds)."""
    x = _tanh_check_inputs()
    return bool(np.array_equal(tanh_formula(x), _tanh_loop(x), equal_nan=True))


def tanh_exact(x: np.ndarray) -> np.ndarray:
    """``math.tanh`` elementwise (numpy's SIMD tanh differs from the C library's in the last bit):
    the C library's formula on numpy's ``expm1`` where it is exact here, else ``math.tanh``."""
    x = np.asarray(x, dtype=float)
    return tanh_formula(x) if tanh_formula_is_exact() else _tanh_loop(x)


def exp_exact(x: np.ndarray) -> np.ndarray:
    """``math.exp`` elementwise."""
    x = np.asarray(x, dtype=float)
    return np.fromiter(map(math.exp, x.ravel().tolist()), float, count=x.size).reshape(x.shape)


def _pypow(x: float, y: float) -> float:
    """Python's ``x ** y`` for floats, with numpy's answers where Python raises."""
    try:
        r = x ** y
        return math.nan if isinstance(r, complex) else r  # a negative base, a fractional exponent
    except OverflowError:
        return math.inf
    except ZeroDivisionError:  # 0.0 ** negative
        return math.inf


def _pow_loop(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.fromiter(map(_pypow, x.ravel().tolist(), y.ravel().tolist()), float, count=x.size).reshape(x.shape)


@functools.lru_cache(maxsize=256)
def power_is_exact(y: float) -> bool:
    """Whether numpy's ``power(x, y)`` is the C library's ``pow`` here for this exponent (checked
    once per exponent on ~200,000 bases from 1e-8 to 1e8, zero and the specials). numpy builds
    with AVX-512 use SVML's pow, which differs from glibc's in the last bit for ~5 % of bases."""
    with np.errstate(all="ignore"):
        x = np.concatenate([np.geomspace(1e-8, 1e8, 200_001), [0.0, 1.0, np.inf, np.nan, 5e-324, 1e300]])
        return bool(np.array_equal(np.power(x, np.full(x.shape, y)), _pow_loop(x, np.full(x.shape, y)),
                                   equal_nan=True))


def pow_exact(x: np.ndarray, y) -> np.ndarray:
    """Python's ``x ** y`` for non-negative float bases, elementwise: the C library's ``pow``.
    numpy's ``power`` where it is that function here (``power_is_exact`` for every exponent
    present), else element by element. An array exponent keeps numpy off its ``x ** 2 -> x * x``
    fast path, which rounds differently from ``pow``."""
    x = np.asarray(x, dtype=float)
    if isinstance(y, (int, float)):
        exact = power_is_exact(float(y))
        y = filled(x.shape, float(y))
    else:
        y = np.asarray(y, dtype=float)
        if y.shape != x.shape:
            y = np.broadcast_to(y, x.shape).copy()
        first = float(y.flat[0]) if y.size else 0.0
        exact = bool((y == first).all()) and power_is_exact(first) if y.size else True
        if not exact and y.size:
            exact = all(power_is_exact(float(e)) for e in np.unique(y))
    return np.power(x, y) if exact else _pow_loop(x, y)


_FILLED: dict = {}


def filled(shape: tuple, value, dtype=float) -> np.ndarray:
    """A read-only array of ``shape`` full of ``value``, made once per (shape, value, dtype): the
    step loop asks for the same few every step."""
    key = (shape, value, dtype)
    a = _FILLED.get(key)
    if a is None:
        if len(_FILLED) >= 256:
            _FILLED.clear()
        a = np.full(shape, value, dtype=dtype)
        a.setflags(write=False)
        _FILLED[key] = a
    return a
