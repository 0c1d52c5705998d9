"""Consensus metrics, batched: the agent axis is last, the time axis (where there is one) first.

Shapes: ``x, r (K+1, ..., n)`` trajectories at times ``t (K+1,)``; ``u (K, ..., n)`` the held
inputs of the K steps; ``x0 (..., n)``. Results have the batch shape ``(...)``. The norms are
written with bare ufunc reductions (the values of ``np.linalg.norm``, without its Python layer):
the env engine calls them on every step (the compiled backend mirrors them, in float64 with sums
in agent order: :mod:`consensus_env.backends.numba`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError

Array = NDArray[Any]


def final_error(x_final: Array, x0: Array) -> Array:
    """The paper's target: ``max_i |x_i(T) - mean(x(0))|``."""
    return max_deviation(x_final, np.mean(x0, axis=-1, keepdims=True))


def max_deviation(x: Array, target: Array) -> Array:
    """``max_i |x_i - target|`` over agents, ``target`` of shape ``(..., 1)`` (the final error
    against ``target = mean(x(0))``)."""
    return np.maximum.reduce(np.abs(x - target), axis=-1)


def disagreement(x: Array) -> Array:
    """``||x - mean(x) 1||_2`` over agents."""
    d = x - np.add.reduce(x, axis=-1, keepdims=True) / x.shape[-1]
    return np.sqrt(np.add.reduce(d * d, axis=-1))


def tracking_error(x: Array, r: Array) -> Array:
    """``||x - r||_2`` over agents."""
    e = x - r
    return np.sqrt(np.add.reduce(e * e, axis=-1))


def tracking_ise(x: Array, r: Array, t: Array) -> Array:
    """Integral of squares ``int_0^T ||x - r||^2 dt`` by the trapezoidal rule on the grid ``t``."""
    sq = np.sum((x - r) ** 2, axis=-1)
    return np.trapezoid(sq, t, axis=0)


def control_effort(u: Array, dt: float) -> Array:
    """``int_0^T ||u||^2 dt``, exact for the held (zero-order-hold) input."""
    return np.sum(u**2, axis=(0, -1)) * dt


def time_to_consensus(x: Array, t: Array, x0: Array, eps: float = 0.01) -> Array:
    """First time after which ``max_i |x_i - mean(x(0))| <= eps`` holds to the end of the run.

    ``inf`` where the run never settles within ``eps``.
    """
    err = np.max(np.abs(x - np.mean(x0, axis=-1, keepdims=True)[None]), axis=-1)  # (K+1, ...)
    outside = err > eps
    # index of the last sample outside the band; settled from the next sample on
    rev = outside[::-1]
    any_out = rev.any(axis=0)
    last_out = outside.shape[0] - 1 - np.argmax(rev, axis=0)
    idx = np.where(any_out, last_out + 1, 0)
    tt = np.append(t, np.inf)
    return np.asarray(tt[idx], dtype=np.float64)


#: ``eps`` of the log consensus error: errors below ``1e-4`` of the initial spread count as reached.
LOG_ERROR_EPS = 1e-4
#: Cap of the relative error inside the log: a run ``1e3`` times its initial spread away has failed,
#: and a diverging run's terms stay finite (``log10(eps + cap)``, about 3).
LOG_ERROR_CAP = 1e3


def rms(v: Array) -> Array:
    """``sqrt(mean(v^2))`` over the last axis, without overflow: where ``v^2`` would overflow the
    entries are scaled by their largest magnitude first (the same value, exactly where nothing
    overflows)."""
    v = np.asarray(v, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.sqrt(np.mean(v * v, axis=-1))
    bad = ~np.isfinite(out)
    if np.any(bad):
        m = np.max(np.abs(v), axis=-1, keepdims=True)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            scaled = m[..., 0] * np.sqrt(np.mean((v / m) ** 2, axis=-1))
        out = np.where(bad, scaled, out)
    return out


def initial_spread(x0: Array) -> Array:
    """``s0 = RMS_i |x_i(0) - mean(x(0))|``, shape ``(...)``, floored at the smallest positive
    float64 (an ``x0`` already at consensus then makes every later deviation count as capped)."""
    x0 = np.asarray(x0, dtype=np.float64)
    d = x0 - np.mean(x0, axis=-1, keepdims=True)
    return np.maximum(rms(d), np.finfo(np.float64).tiny)


def log_error_term(x: Array, x0_mean: Array, s0: Array) -> Array:
    """One step's term of :func:`log_consensus_error`:
    ``log10(eps + min(RMS_i |x_i - mean(x(0))| / s0, cap))`` for ``x (..., n)``, ``x0_mean (..., 1)``
    (or broadcastable) and ``s0 (...)``; shape ``(...)``. The one formula the ``"log_error"``
    reward and the metric share."""
    rel = rms(np.asarray(x, dtype=np.float64) - x0_mean) / s0
    return np.log10(LOG_ERROR_EPS + np.minimum(rel, LOG_ERROR_CAP))


def log_consensus_error(x: Array, steps: Array | None = None) -> Array:
    """The benchmark's primary metric ``J`` (lower is better) of runs ``x (K+1, ..., n)`` (``x[0]``
    the initial state):

        J = (1/K) sum_{k=1..K} log10(eps + min(RMS_i |x_i(t_k) - mean(x(0))| / s0, cap)),
        s0 = RMS_i |x_i(0) - mean(x(0))|,

    with ``eps =`` :data:`LOG_ERROR_EPS` and ``cap =`` :data:`LOG_ERROR_CAP`. Scale-free: the
    same for ``x`` and ``c x + b`` (``c != 0``). ``steps (...)``: steps a run actually took (a
    diverged run ends early); its later terms hold the last one, so ``J`` stays finite and counts
    the failure for the whole horizon. Entries of ``x`` past a run's end are ignored.
    Returns ``(...)``; ``J`` lies in ``[log10(eps), log10(eps + cap)]``.
    """
    x = np.asarray(x, dtype=np.float64)
    k = x.shape[0] - 1
    if k < 1:
        raise InvalidParameterError("x: need at least one step after the initial state (K >= 1)")
    x0 = x[0]
    terms = log_error_term(x[1:], np.mean(x0, axis=-1, keepdims=True), initial_spread(x0))  # (K, ...)
    if steps is None:
        return np.mean(terms, axis=0)
    s = np.broadcast_to(np.asarray(steps), terms.shape[1:])
    if np.any(s < 1) or np.any(s > k):
        raise InvalidParameterError(f"steps: must lie in 1..{k}, got {np.asarray(steps).tolist()}")
    idx = np.minimum(np.arange(k).reshape((k,) + (1,) * s.ndim), s - 1)  # hold the last term
    return np.mean(np.take_along_axis(terms, idx, axis=0), axis=0)
