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
