"""Pure dynamics of the plant and the reference model, batched over rows ``(B, n)``: no state.

Plant (paper eq. (1)) and reference model (eq. (3), Remark 2)::

    dx_i/dt = -alpha_i(t) x_i + sum_{j~i} beta_ij(t) x_j + u_i
    dr_i/dt = -sum_{j~i} xi_ij (r_i - r_j)

Array-generic: the plant's and reference model's right-hand sides (:func:`plant_rhs`,
:func:`reference_rhs`), the coefficients of every variation model (:func:`coefficients_at`),
one RK4 step (:func:`rk4_step`) and the RK4 advance over a step with the coefficients at the
stage times (:func:`rk4_advance`), the zero-order-hold step (:func:`zoh_step`) and the divergence
guard (:func:`within_bound`, :func:`guard`) take numpy arrays or torch tensors alike: the numpy
backend and the torch backend run this code (``xp``: the array module, ``numpy`` or ``torch``).
The sparse neighbour sum, the one operation the two libraries spell differently, is passed in:
:func:`coupling` in numpy, ``scatter_add`` in the torch backend. The compiled kernels
(:mod:`consensus_env.backends.compiled`) mirror the same operations (tested equal). numpy only:
:func:`plant_matrix` (the dense ``A``) and :func:`zoh_discretise` (the exact zero-order-hold
discretisation of a constant ``A``, by :func:`expm_small`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from consensus_env.graphs import Graph

FloatArray = NDArray[np.float64]
#: ``(x (B, n), weight (B, E) or (E,)) -> (B, n)``: a graph's sparse neighbour sum in one array library.
NeighbourSum = Callable[[Any, Any], Any]


def coupling(graph: Graph, x: FloatArray, weight: FloatArray) -> FloatArray:
    """Sparse neighbour sum ``y_i = sum_{k: row_k = i} weight_k x_{col_k}``; ``x (B, n)``,
    ``weight (B, E)`` or ``(E,)``; returns ``(B, n)``. Cost ``O(B E)``. numpy (the torch
    backend's is ``scatter_add``).

    ``np.add.reduceat`` over the CSR offsets: correct because a (connected) :class:`Graph` has
    every degree ``>= 1``, so the offsets strictly increase (reduceat would return the element
    itself, not 0, for an empty segment)."""
    return np.add.reduceat(weight * x[:, graph.col], graph.indptr[:-1], axis=1)


def plant_rhs(nsum: NeighbourSum, x: Any, u: Any, alpha: Any, beta: Any) -> Any:
    """Right-hand side of the plant, ``-alpha x + sum_j beta_ij x_j + u``; all ``(B, n)`` except
    ``beta (B, E)``; ``nsum`` the graph's neighbour sum (:func:`coupling` in numpy)."""
    return -alpha * x + nsum(x, beta) + u


def reference_rhs(nsum: NeighbourSum, r: Any, xi_dir: Any, xi_diag: Any) -> Any:
    """Right-hand side of the reference model, ``sum_j xi_ij r_j - xi_ii r_i``; ``xi_dir (E,)``
    the weights per directed edge, ``xi_diag (n,)`` their row sums."""
    return nsum(r, xi_dir) - r * xi_diag


class CoefficientArrays(NamedTuple):
    """A coefficient batch's arrays (:class:`~consensus_env.coefficients.CoefficientBatch`), of
    either array library: ``alpha_bar (b, n)``, ``beta_bar (b, E)``, ``omega (b, K)`` float64,
    ``weight (b, K)``, the cosines and sines of the phases ``cos_alpha, sin_alpha (b, n, K)``,
    ``cos_beta, sin_beta (b, E, K)``; ``K = 0``: constant coefficients."""

    alpha_bar: Any
    beta_bar: Any
    omega: Any
    weight: Any
    cos_alpha: Any
    sin_alpha: Any
    cos_beta: Any
    sin_beta: Any


def coefficients_at(xp: Any, c: CoefficientArrays, amplitude: float, t: Any) -> tuple[Any, Any]:
    """``alpha (b, n)`` and ``beta (b, E)`` at per-row times ``t (b,)`` float64:
    ``bar (1 + A sum_k w_k sin(omega_k t + phi_k))`` for every variation model (``K = 0``: the
    nominal arrays themselves), with ``sin(omega t + phi) = sin(omega t) cos(phi) + cos(omega t)
    sin(phi)``. ``omega t`` and its sine and cosine are formed in float64 and rounded once to the
    coefficients' dtype."""
    if c.omega.shape[1] == 0:
        return c.alpha_bar, c.beta_bar
    arg = c.omega * t[:, None]  # (b, K), float64
    s, co = xp.sin(arg), xp.cos(arg)
    if c.alpha_bar.dtype != arg.dtype:
        s, co = xp.asarray(s, dtype=c.alpha_bar.dtype), xp.asarray(co, dtype=c.alpha_bar.dtype)
    w = c.weight
    return (c.alpha_bar * (1.0 + amplitude * _modes(w, s, co, c.cos_alpha, c.sin_alpha)),
            c.beta_bar * (1.0 + amplitude * _modes(w, s, co, c.cos_beta, c.sin_beta)))


def _modes(w: Any, s: Any, c: Any, cph: Any, sph: Any) -> Any:
    """``sum_k w_k (s_k cos(phi_ik) + c_k sin(phi_ik))`` for ``w, s, c (b, K)``, ``cph, sph (b, m, K)``;
    a fixed sequential order over ``k``, so a row's value does not depend on the batch."""
    acc = w[:, 0, None] * (s[:, 0, None] * cph[:, :, 0] + c[:, 0, None] * sph[:, :, 0])
    for k in range(1, w.shape[1]):
        acc = acc + w[:, k, None] * (s[:, k, None] * cph[:, :, k] + c[:, k, None] * sph[:, :, k])
    return acc


def rk4_step(f: Any, y: Any, h: float, c0: tuple[Any, ...], c1: tuple[Any, ...],
             c2: tuple[Any, ...]) -> Any:
    """One classical RK4 step of ``dy/dt = f(y, *c)``, the parameters ``c0, c1, c2`` taken at
    ``t, t + h/2, t + h``."""
    k1 = f(y, *c0)
    k2 = f(y + 0.5 * h * k1, *c1)
    k3 = f(y + 0.5 * h * k2, *c1)
    k4 = f(y + h * k3, *c2)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_advance(plant: Callable[[Any, Any, Any], Any], reference: Callable[[Any], Any], x: Any, r: Any,
                t: Any, h: float, substeps: int, coefficients: Callable[[Any], tuple[Any, Any]],
                time_varying: bool, link_up: Any = None) -> tuple[Any, Any]:
    """``substeps`` RK4 steps of ``h`` of the plant ``dx/dt = plant(x, alpha, beta)`` (the input
    held) and the reference model ``dr/dt = reference(r)`` from per-row times ``t (B,)``, the
    coefficients (``coefficients(t) -> (alpha, beta)``) taken at the stage times ``t, t + h/2,
    t + h`` (once per substep when not ``time_varying``) and ``beta`` times ``link_up (B, E)``
    (the link state; ``None``: all links up)."""
    for _ in range(substeps):
        a0, b0 = coefficients(t)
        a1, b1 = coefficients(t + 0.5 * h) if time_varying else (a0, b0)
        a2, b2 = coefficients(t + h) if time_varying else (a0, b0)
        if link_up is not None:  # lost links: beta_ij = 0 at every stage
            b0, b1, b2 = b0 * link_up, b1 * link_up, b2 * link_up
        x = rk4_step(plant, x, h, (a0, b0), (a1, b1), (a2, b2))
        r = rk4_step(reference, r, h, (), (), ())
        t = t + h
    return x, r


def zoh_step(xp: Any, zoh: Any, psi_t: Any, x: Any, r: Any, u: Any) -> tuple[Any, Any]:
    """The exact method's step: ``x+ = Phi x + Gamma u`` per row (``zoh = (Phi, Gamma)``, each
    ``(B, n, n)``) and ``r+ = r Psi^T`` (``psi_t (n, n)``); one ``(1, n) @ (n, n)`` product per
    row, so a row's result does not depend on ``B``."""
    x_new = xp.matmul(zoh[0], x[:, :, None])[:, :, 0] + xp.matmul(zoh[1], u[:, :, None])[:, :, 0]
    return x_new, xp.matmul(r[:, None, :], psi_t)[:, 0, :]


# ---------------------------------------------------------------------------- divergence guard
def within_bound(x: Any, bound: float) -> Any:
    """``(B,)``: whether every ``|x_i| <= bound`` in each row (False for NaN too)."""
    return (abs(x) <= bound).all(axis=1)


def guard_cap(bound: float, dtype: Any) -> float:
    """Where the guard clips a diverging row: ``2 bound``, at most the largest finite value of
    the (numpy) state ``dtype``, so that the clipped state is finite in that dtype."""
    return min(2.0 * float(bound), float(np.finfo(dtype).max))


def guard(xp: Any, x: Any, r: Any, t: Any, diverged: Any, x_new: Any, r_new: Any, within: Any, dt: float,
          cap: float) -> tuple[Any, Any, Any, Any, Any]:
    """The divergence guard (the rule in :mod:`consensus_env.core`'s docstring): from ``x, r (B, n)``,
    ``t, diverged (B,)`` and a step's unguarded ``x_new, r_new`` with ``within``
    (:func:`within_bound`), the new ``x, r, t, diverged`` and the newly diverged rows ``(B,)``: a
    live row out of the bound counts its step and keeps ``x_new`` clipped to ``+-cap``
    (:func:`guard_cap`; its previous ``x`` where that is NaN); a diverged row stays frozen."""
    live = ~diverged
    newly = live & ~within
    x_new = xp.clip(x_new, -cap, cap)  # +-inf -> +-cap; NaN stays NaN
    keep_x = live & ~xp.isnan(x_new).any(axis=1)
    return (xp.where(keep_x[:, None], x_new, x), xp.where(live[:, None], r_new, r),
            xp.where(live, t + dt, t), diverged | newly, newly)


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
