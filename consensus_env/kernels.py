"""Compiled kernels for the core's hot loops (numba, an optional dependency).

numba is optional (``pip install consensus_env[fast]``). Without it, or with the environment
variable ``CONSENSUS_ENV_NUMBA=0``, :data:`AVAILABLE` is False and every caller takes its plain
numpy path (the reference path); the compiled kernels give the same results to round-off, and
the tests check that on random scenarios.

Kernels (each row of a batch is computed by the same sequential code, so row ``b``'s result
never depends on the batch size ``B``; large batches run rows in parallel with ``prange``):

* :func:`rk4_sparse` -- one fused RK4 step of plant and reference model on the edge list (CSR),
  the time-varying coefficients evaluated at the stage times inside the kernel from the
  per-coefficient ``cos(phase)``, ``sin(phase)`` stored at reset; cost linear in edges.
* :func:`exact` -- the zero-order-hold step ``x+ = Phi x + Gamma u``, ``r+ = Psi r``.
* :func:`local_observation` -- the ``(B, n, size)`` local observations of
  :class:`~consensus_env.observations.LocalObservation`.

The kernels write only into the fresh output arrays they are given, and also report whether
the input ``u`` was finite, so the core can raise before committing any state.
"""

from __future__ import annotations

import importlib.util
import math
import os
from typing import Any

import numpy as np
from numpy.typing import NDArray

HAVE_NUMBA: bool = importlib.util.find_spec("numba") is not None  # imported lazily, on first use

#: True when the compiled kernels can be used (numba installed and not disabled).
AVAILABLE: bool = HAVE_NUMBA and os.environ.get("CONSENSUS_ENV_NUMBA", "1") != "0"

BACKENDS = ("auto", "numpy", "numba")

#: Batches with fewer than this many row-edges (``B * (n + E) * substeps``) per step run serially:
#: below it, waking the thread pool costs more than it saves (measured, ``consensus-bench``).
PARALLEL_MIN_WORK = 30_000

Array = NDArray[Any]


def resolve_backend(backend: str) -> str:
    """``"auto"`` -> ``"numba"`` when :data:`AVAILABLE`, else ``"numpy"``; ``"numba"`` without
    numba raises :class:`~consensus_env.errors.InvalidParameterError`."""
    from consensus_env.errors import InvalidParameterError

    if backend not in BACKENDS:
        raise InvalidParameterError(f"backend: must be one of {list(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "numba" if AVAILABLE else "numpy"
    if backend == "numba" and not AVAILABLE:
        why = "not installed (pip install numba)" if not HAVE_NUMBA else "disabled by CONSENSUS_ENV_NUMBA=0"
        raise InvalidParameterError(f"backend: 'numba' is {why}; use 'numpy' or 'auto'")
    return backend


# ---------------------------------------------------------------------------- kernel bodies
# Plain Python functions, compiled on first use by :func:`_jit` (which also swaps in numba's
# ``prange`` and the compiled helpers, the globals the bodies call).
prange = range


def _coeff_stage(b: int, ts: float, omega: Array, weight: Array, bar: Array, cph: Array, sph: Array,
                 sc: Array, amp: Any, one: Any, out: Array) -> None:
    """``out[i] = bar[b, i] (1 + A sum_k w_k (sin(w_k t) cos(phi_ik) + cos(w_k t) sin(phi_ik)))``,
    the same operations in the same order as :meth:`CoefficientBatch.evaluate`."""
    kk = omega.shape[1]
    for k in range(kk):
        arg = omega[b, k] * ts  # float64, then rounded to the state dtype by the store
        sc[k] = math.sin(arg)
        sc[kk + k] = math.cos(arg)
    for i in range(out.shape[0]):
        acc = weight[b, 0] * (sc[0] * cph[b, i, 0] + sc[kk] * sph[b, i, 0])
        for k in range(1, kk):
            acc = acc + weight[b, k] * (sc[k] * cph[b, i, k] + sc[kk + k] * sph[b, i, k])
        out[i] = bar[b, i] * (one + amp * acc)


def _rhs(b: int, xv: Array, rv: Array, al: Array, be: Array, u: Array, indptr: Array, col: Array,
         xi_dir: Array, xi_diag: Array, kx: Array, kr: Array) -> None:
    """Plant and reference right-hand sides in one pass over the edges:
    ``kx = -alpha x + sum beta x_j + u``, ``kr = sum xi r_j - xi_ii r``."""
    for i in range(xv.shape[0]):
        lo, hi = indptr[i], indptr[i + 1]
        j = col[lo]
        ax = be[lo] * xv[j]
        ar = xi_dir[lo] * rv[j]
        for e in range(lo + 1, hi):
            j = col[e]
            ax = ax + be[e] * xv[j]
            ar = ar + xi_dir[e] * rv[j]
        kx[i] = -al[i] * xv[i] + ax + u[b, i]
        kr[i] = ar - rv[i] * xi_diag[i]


def _rk4_sparse_body(x: Array, r: Array, u: Array, t: Array, h: float, substeps: int, consts: Array,
                     abar: Array, bbar: Array, cpa: Array, spa: Array, cpb: Array, spb: Array,
                     weight: Array, omega: Array, indptr: Array, col: Array, xi_dir: Array,
                     xi_diag: Array, chunk: int, x_out: Array, r_out: Array, within: Array
                     ) -> tuple[int, int]:
    bsz, n = x.shape
    ne = col.shape[0]
    kk = omega.shape[1]
    tv = kk > 0
    h2, hh, h6, two, one, amp, bound = (consts[0], consts[1], consts[2], consts[3], consts[4],
                                        consts[5], consts[6])
    nchunks = (bsz + chunk - 1) // chunk
    bad_u = 0
    out_of_bound = 0
    for c in prange(nchunks):
        xc = np.empty(n, x.dtype)
        rc = np.empty(n, x.dtype)
        xs = np.empty(n, x.dtype)
        rs = np.empty(n, x.dtype)
        kx = np.empty((4, n), x.dtype)
        kr = np.empty((4, n), x.dtype)
        al = np.empty((3, n), x.dtype)
        be = np.empty((3, ne), x.dtype)
        sc = np.empty(2 * kk, x.dtype)
        for b in range(c * chunk, min(bsz, (c + 1) * chunk)):
            for i in range(n):
                if not math.isfinite(u[b, i]):
                    bad_u += 1
                    break
            for i in range(n):
                xc[i] = x[b, i]
                rc[i] = r[b, i]
            tb = t[b]
            for _ in range(substeps):
                if tv:  # stage times t, t + h/2, t + h (the reference's float operations)
                    for st in range(3):
                        ts = tb if st == 0 else (tb + 0.5 * h if st == 1 else tb + h)
                        _coeff_stage(b, ts, omega, weight, abar, cpa, spa, sc, amp, one, al[st])
                        _coeff_stage(b, ts, omega, weight, bbar, cpb, spb, sc, amp, one, be[st])
                for s in range(4):  # k1 at t, k2 and k3 at t + h/2, k4 at t + h
                    ci = (s + 1) // 2
                    a_s = al[ci] if tv else abar[b]
                    b_s = be[ci] if tv else bbar[b]
                    xin = xc if s == 0 else xs
                    rin = rc if s == 0 else rs
                    _rhs(b, xin, rin, a_s, b_s, u, indptr, col, xi_dir, xi_diag, kx[s], kr[s])
                    if s < 3:
                        f = h2 if s < 2 else hh
                        for i in range(n):
                            xs[i] = xc[i] + f * kx[s, i]
                            rs[i] = rc[i] + f * kr[s, i]
                for i in range(n):
                    xc[i] = xc[i] + h6 * (kx[0, i] + two * kx[1, i] + two * kx[2, i] + kx[3, i])
                    rc[i] = rc[i] + h6 * (kr[0, i] + two * kr[1, i] + two * kr[2, i] + kr[3, i])
                tb = tb + h
            ok = True
            for i in range(n):
                x_out[b, i] = xc[i]
                r_out[b, i] = rc[i]
                if not abs(xc[i]) <= bound:  # False for NaN too
                    ok = False
            within[b] = ok
            if not ok:
                out_of_bound += 1
    return bad_u, out_of_bound


def _exact_body(phi: Array, gamma: Array, psi_t: Array, x: Array, u: Array, r: Array, bound_arr: Array,
                x_out: Array, r_out: Array, within: Array) -> tuple[int, int]:
    bsz, n = x.shape
    bound = bound_arr[0]
    bad_u = 0
    out_of_bound = 0
    for b in prange(bsz):
        for i in range(n):
            if not math.isfinite(u[b, i]):
                bad_u += 1
                break
        ok = True
        for i in range(n):
            sx = phi[b, i, 0] * x[b, 0]
            su = gamma[b, i, 0] * u[b, 0]
            sr = r[b, 0] * psi_t[0, i]
            for j in range(1, n):
                sx = sx + phi[b, i, j] * x[b, j]
                su = su + gamma[b, i, j] * u[b, j]
                sr = sr + r[b, j] * psi_t[j, i]
            v = sx + su
            x_out[b, i] = v
            r_out[b, i] = sr
            if not abs(v) <= bound:
                ok = False
        within[b] = ok
        if not ok:
            out_of_bound += 1
    return bad_u, out_of_bound


def _observation_body(x: Array, r: Array, table: Array, mask: Array, prev: Array, t: Array,
                      horizon: float, flags: Array, out: Array) -> None:
    bsz, n = x.shape
    d = table.shape[1]
    has_prev, has_time = flags[0], flags[1]
    ip = 3 + 3 * d
    it = ip + 1 if has_prev else ip
    for b in prange(bsz):
        tf = t[b] / horizon if has_time else 0.0
        for i in range(n):
            xi = x[b, i]
            ri = r[b, i]
            out[b, i, 0] = xi
            out[b, i, 1] = ri
            out[b, i, 2] = xi - ri
            for s in range(d):
                j = table[i, s]
                m = mask[i, s]
                out[b, i, 3 + s] = x[b, j] * m
                out[b, i, 3 + d + s] = r[b, j] * m
                out[b, i, 3 + 2 * d + s] = m
            if has_prev:
                out[b, i, ip] = prev[b, i]
            if has_time:
                out[b, i, it] = tf


_JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
_BODIES = {"rk4_sparse": _rk4_sparse_body, "exact": _exact_body, "observation": _observation_body}
_compiled: dict[tuple[str, bool], Any] = {}


def _jit(name: str, parallel: bool) -> Any:
    """The compiled (lazily, cached on disk) serial or ``prange``-parallel version of a body."""
    fn = _compiled.get((name, parallel))
    if fn is None:
        import numba

        g = globals()
        if g["prange"] is range:
            g["prange"] = numba.prange
            g["_coeff_stage"] = numba.njit(inline="always", **_JIT_OPTIONS)(_coeff_stage)
            g["_rhs"] = numba.njit(inline="always", **_JIT_OPTIONS)(_rhs)
        fn = _compiled[(name, parallel)] = numba.njit(parallel=parallel, **_JIT_OPTIONS)(_BODIES[name])
    return fn


def num_threads() -> int:
    """Threads the parallel kernels use (numba's pool; 1 without numba)."""
    if not AVAILABLE:
        return 1
    import numba

    return int(numba.get_num_threads())


# ---------------------------------------------------------------------------- public wrappers
def rk4_sparse(x: Array, r: Array, u: Array, t: Array, h: float, substeps: int, *, abar: Array,
               bbar: Array, cpa: Array, spa: Array, cpb: Array, spb: Array, weight: Array, omega: Array,
               amplitude: float, indptr: Array, col: Array, xi_dir: Array, xi_diag: Array, bound: float
               ) -> tuple[Array, Array, Array, int, int]:
    """One RK4 step (``substeps`` substeps of ``h`` seconds) of all rows, compiled.

    Shapes: ``x, r, u, abar (B, n)``, ``t (B,)`` float64, ``bbar (B, E)``, ``cpa, spa (B, n, K)``
    and ``cpb, spb (B, E, K)`` the cosines and sines of the phases, ``weight (B, K)``,
    ``omega (B, K)`` float64 (``K = 0``: constant coefficients), ``indptr (n + 1,)``,
    ``col, xi_dir (E,)``, ``xi_diag (n,)``. All float arrays in the state dtype except ``t``, ``omega``.

    Returns ``x_new, r_new (B, n)``, ``within (B,)`` (``|x_new| <= bound`` and finite), the number
    of rows whose ``u`` was not finite and the number of rows out of bound.
    """
    dtype = x.dtype
    bsz, n = x.shape
    consts = np.array([0.5 * h, h, h / 6.0, 2.0, 1.0, amplitude, bound], dtype=dtype)
    x_out = np.empty_like(x)
    r_out = np.empty_like(r)
    within = np.empty(bsz, dtype=np.bool_)
    work = bsz * (n + col.shape[0]) * substeps
    parallel = bsz > 1 and work >= PARALLEL_MIN_WORK
    chunk = max(1, -(-bsz // (4 * num_threads()))) if parallel else bsz
    fn = _jit("rk4_sparse", parallel)
    bad_u, oob = fn(x, r, u, t, float(h), int(substeps), consts, abar, bbar, cpa, spa, cpb, spb, weight,
                    omega, indptr, col, xi_dir, xi_diag, chunk, x_out, r_out, within)
    return x_out, r_out, within, int(bad_u), int(oob)


def exact(phi: Array, gamma: Array, psi_t: Array, x: Array, u: Array, r: Array, bound: float
          ) -> tuple[Array, Array, Array, int, int]:
    """Zero-order-hold step ``x+ = Phi x + Gamma u`` (``phi, gamma (B, n, n)``) and
    ``r+ = r psi_t`` (``psi_t (n, n)``); returns as :func:`rk4_sparse`."""
    bsz, n = x.shape
    x_out = np.empty_like(x)
    r_out = np.empty_like(r)
    within = np.empty(bsz, dtype=np.bool_)
    parallel = bsz > 1 and bsz * n * n >= PARALLEL_MIN_WORK
    fn = _jit("exact", parallel)
    bad_u, oob = fn(phi, gamma, psi_t, x, u, r, np.array([bound], dtype=x.dtype), x_out, r_out, within)
    return x_out, r_out, within, int(bad_u), int(oob)


_NO_ROWS = np.zeros((1, 1))
_NO_T = np.zeros(1)


def local_observation(x: Array, r: Array, table: Array, mask: Array, out: Array, *,
                      prev_action: Array | None = None, t: Array | None = None,
                      horizon: float = 1.0) -> Array:
    """Fill ``out (B, n, size)`` with the local observations (layout of
    :class:`~consensus_env.observations.LocalObservation`) and return it. ``table, mask (n, D)``
    are the padded neighbour table (padding pointing at any valid agent) and the static mask."""
    bsz, n = x.shape
    flags = np.array([prev_action is not None, t is not None], dtype=np.bool_)
    prev = _NO_ROWS if prev_action is None else prev_action
    tt = _NO_T if t is None else t
    parallel = bsz > 1 and bsz * n * out.shape[2] >= 4 * PARALLEL_MIN_WORK
    _jit("observation", parallel)(x, r, table, mask, prev, tt, float(horizon), flags, out)
    return out
