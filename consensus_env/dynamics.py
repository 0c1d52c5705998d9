"""Pure dynamics of the plant and the reference model, batched over rows ``(B, n)``: no state.

Plant (paper eq. (1)) and reference model (eq. (3), Remark 2)::

    dx_i/dt = -alpha_i(t) x_i + sum_{j~i} beta_ij(t) x_j + u_i
    dr_i/dt = -sum_{j~i} xi_ij (r_i - r_j)

The right-hand sides (:func:`plant_rhs`, :func:`reference_rhs`) work on the edge list (CSR, cost
linear in edges), :func:`plant_matrix` builds the dense ``A``; :func:`rk4_step` is one classical
RK4 step of any of them (array-generic: numpy arrays, or torch tensors in the torch backend);
:func:`zoh_discretise` is the exact zero-order-hold step of a constant ``A``.
:class:`~consensus_env.core.ConsensusCore` holds the state; the backends
(:mod:`consensus_env.backends`) step it with these functions or a compiled mirror of them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg

from consensus_env.coefficients import FloatArray
from consensus_env.graphs import Graph


def coupling(graph: Graph, x: FloatArray, weight: FloatArray) -> FloatArray:
    """Sparse neighbour sum ``y_i = sum_{k: row_k = i} weight_k x_{col_k}``; ``x (B, n)``,
    ``weight (B, E)`` or ``(E,)``; returns ``(B, n)``. Cost ``O(B E)``.

    ``np.add.reduceat`` over the CSR offsets: correct because a (connected) :class:`Graph` has
    every degree ``>= 1``, so the offsets strictly increase (reduceat would return the element
    itself, not 0, for an empty segment)."""
    return np.add.reduceat(weight * x[:, graph.col], graph.indptr[:-1], axis=1)


def rk4_step(f: Any, y: Any, h: float, c0: tuple[Any, ...], c1: tuple[Any, ...],
             c2: tuple[Any, ...]) -> Any:
    """One classical RK4 step of ``dy/dt = f(y, *c)``, the parameters ``c0, c1, c2`` taken at
    ``t, t + h/2, t + h``. Array-generic: numpy arrays here, torch tensors in the torch backend."""
    k1 = f(y, *c0)
    k2 = f(y + 0.5 * h * k1, *c1)
    k3 = f(y + 0.5 * h * k2, *c1)
    k4 = f(y + h * k3, *c2)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def plant_rhs(graph: Graph, x: FloatArray, u: FloatArray, alpha: FloatArray, beta: FloatArray
              ) -> FloatArray:
    """Pure right-hand side of the plant, all ``(B, n)`` except ``beta (B, E)``."""
    return -alpha * x + coupling(graph, x, beta) + u


def reference_rhs(graph: Graph, r: FloatArray, xi_dir: FloatArray) -> FloatArray:
    """Pure right-hand side of the reference model; ``xi_dir (E,)`` weights per directed edge."""
    return coupling(graph, r, xi_dir) - r * np.add.reduceat(xi_dir, graph.indptr[:-1])


def plant_matrix(graph: Graph, alpha: FloatArray, beta: FloatArray) -> FloatArray:
    """Dense ``(B, n, n)`` plant matrices ``A = -diag(alpha) + B(beta)`` from ``alpha (B, n)``,
    ``beta (B, E)``."""
    b = alpha.shape[0]
    a = np.zeros((b, graph.n, graph.n), dtype=alpha.dtype)
    a[:, graph.row, graph.col] = beta
    idx = np.arange(graph.n)
    a[:, idx, idx] = -alpha
    return a


def zoh_discretise(a: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of ``dx/dt = A x + u``; ``a (B, n, n)``.

    Returns ``Phi = expm(A dt)`` and ``Gamma = int_0^dt expm(A s) ds``, both ``(B, n, n)``.
    """
    b, n, _ = a.shape
    m = np.zeros((b, 2 * n, 2 * n), dtype=np.float64)
    m[:, :n, :n] = a * dt
    m[:, :n, n:] = np.eye(n) * dt
    with np.errstate(over="ignore", invalid="ignore"):  # a wildly unstable A overflows to inf
        em = expm_small(m) if 2 * n <= SMALL_EXPM else scipy.linalg.expm(m)
    return em[:, :n, :n], em[:, :n, n:]


SMALL_EXPM = 64
"""Matrices up to this size (``n <= 32`` agents) are exponentiated by :func:`expm_small` (matrix
products, which OpenBLAS runs single-threaded up to 64 x 64)."""


#: ``_TAYLOR_THETA[q - 1]``: the largest 1-norm ``theta`` for which the degree-``q`` Taylor
#: polynomial's remainder bound ``theta^(q+1) / (q+1)! * e^theta`` (``e^theta <= e`` for
#: ``theta <= 1``) is below the unit round-off ``2^-53``; increasing in ``q``, above 1 at ``q = 18``.
_TAYLOR_THETA = np.array([(2.0**-53 / math.e * math.factorial(q + 1)) ** (1.0 / (q + 1))
                          for q in range(1, 19)])


def expm_small(m: FloatArray) -> FloatArray:
    """``expm`` of each small matrix of ``m (k, N, N)`` by scaling and squaring with a Taylor
    polynomial: ``exp(M) = T_q(M / 2^s)^(2^s)``, ``s`` per matrix so that ``theta = ||M / 2^s||_1
    <= 1`` and the degree ``q <= 18`` per matrix the smallest whose truncation error bound is
    under round-off (:data:`_TAYLOR_THETA`; e.g. ``q = 8`` at ``theta = 0.04``, an env step's
    ``||A dt||`` at ``dt = 0.01``).

    Matrix products only: no LAPACK solve, whose OpenBLAS worker threads, woken at every reset
    and left spinning, slow the env steps that follow on a machine with few cores. Each matrix's
    result depends on that matrix alone, not on the batch (its own ``s`` and ``q``, the same
    operations)."""
    size = m.shape[1]
    if m.shape[0] == 0:
        return np.empty_like(m, dtype=np.float64)
    norm = np.abs(m).sum(axis=1).max(axis=1)  # (k,) 1-norms (ndarray methods: cheaper on tiny arrays)
    s = None
    if not (norm <= 1.0).all():  # scale the matrices of norm > 1 (or not finite: left as they are)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(norm > 1.0, np.ceil(np.log2(np.where(norm > 1.0, norm, 1.0))), 0.0)
        s = np.where(np.isfinite(s), s, 0.0).astype(np.int64)
        scale = np.ldexp(1.0, s)
        m = m / scale[:, None, None]
        norm = np.where(np.isfinite(norm), norm / scale, 1.0)
    q = np.minimum(np.searchsorted(_TAYLOR_THETA, norm) + 1, 18)  # (k,) degrees
    q_max, q_min = int(q.max()), int(q.min())
    eye = np.eye(size)
    # Horner: T = I + A (I + A/2 (I + ... (I + A/q)))
    if q_min == q_max:  # one matrix, or all of one degree
        p = eye + m / q_max
        for j in range(q_max - 1, 0, -1):
            p = eye + np.matmul(m, p) / j
    else:  # each matrix's Horner starts at its own degree (I + A I / q = I + A / q: the same values)
        p = np.broadcast_to(eye, m.shape).copy()
        for j in range(q_max, 0, -1):
            sel = q >= j
            p[sel] = eye + np.matmul(m[sel], p[sel]) / j
    if s is not None:
        for j in range(int(s.max(initial=0))):
            sq = s > j
            p[sq] = np.matmul(p[sq], p[sq])
    return p


#: Classical RK4 is stable on the negative real axis exactly for ``h * lambda <= RK4_STABILITY``
#: (the real root of ``1 + z/2 + z^2/6 + z^3/24 = 0``, negated).
RK4_STABILITY = 2.785293563405289
