"""Compiled kernels for the core's hot loops (numba, an optional dependency).

numba is optional (``pip install consensus_env[fast]``). Without it, or with the environment
variable ``CONSENSUS_ENV_NUMBA=0``, :data:`AVAILABLE` is False and every caller takes its plain
numpy path (the reference path); the compiled kernels give the same results to round-off, and
the tests check that on random scenarios.

Kernels (each row of a batch is computed by the same sequential code, so row ``b``'s result
never depends on the batch size ``B``; large batches run rows in parallel with ``prange``):

* :func:`prepare_rk4_sparse` -- one fused RK4 step of plant and reference model on the edge list (CSR),
  the time-varying coefficients evaluated at the stage times inside the kernel from the
  per-coefficient ``cos(phase)``, ``sin(phase)`` stored at reset; cost linear in edges.
* :func:`prepare_exact` -- the zero-order-hold step ``x+ = Phi x + Gamma u``, ``r+ = Psi r``.
* :func:`local_observation` -- the ``(B, n, size)`` local observations of
  :class:`~consensus_env.observations.LocalObservation`.
* :func:`clip_states`, :func:`local_reward`, :func:`consensus_metrics` -- the environments'
  per-step clipping, local reward and info metrics, one pass each, and :func:`post_step`, all
  three in one pass (what ``BatchedConsensusEnv.step`` calls).
* :meth:`CompiledStep.bind_env` -- an environment's whole step in one call: the actions, the core
  step (either method), the step counter, :func:`post_step` and :func:`local_observation`, row by
  row, from the same row helpers (what ``BatchedConsensusEnv.step_observe`` calls).

The row helpers (``_exact_row``, ``_rk4_rows``, ``_post_row``, ``_observation_row``, ...) are
inlined into every body that calls them, so a fused body and the separate ones run the same
operations in the same order: the same values, bit for bit (tested).

Measured (``consensus-bench``): at ``B = 1`` a numpy step is dozens of small array operations of
~1 us each, so the compiled step wins by its lower call overhead, and an environment step is
bound by numba's dispatch (~0.1 us per array argument) and Python plumbing; at ``B = 1024`` the
fused RK4 reads each row's state and coefficients once per step instead of once per array
operation.
numba compiles each kernel on first use (seconds to tens of seconds per specialisation on a slow
machine) and caches it on disk next to this module (``cache=True``).

The kernels write only into the fresh output arrays they are given (the fused step also into
its caller's scratch and the step counter, in place), and report whether the input (``u``, or
the actions) was finite, so the caller can raise before committing any state (the fused step
checks the actions before it writes anything).
"""

from __future__ import annotations

import importlib.util
import math
import os
from collections.abc import Callable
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


def _coeff_stages(b: int, tb: float, h: float, omega: Array, weight: Array, bar: Array, cph: Array,
                  sph: Array, sc: Array, amp: Any, one: Any, out: Array) -> None:
    """``out[s, i] = bar[b, i] (1 + A sum_k w_k (sin(w_k t_s) cos(phi_ik) + cos(w_k t_s) sin(phi_ik)))``
    at the three stage times ``t_s = t, t + h/2, t + h`` in one pass over the coefficients, with the
    operations of :meth:`CoefficientBatch.evaluate` in the same order."""
    kk = omega.shape[1]
    for st in range(3):  # the reference's float operations for the stage times
        ts = tb if st == 0 else (tb + 0.5 * h if st == 1 else tb + h)
        for k in range(kk):
            arg = omega[b, k] * ts  # float64, then rounded to the state dtype by the store
            sc[st, k] = math.sin(arg)
            sc[st, kk + k] = math.cos(arg)
    m = out.shape[1]
    w0 = weight[b, 0]
    if kk == 1:  # one mode (sinusoidal): plain loops over the coefficients, which vectorise
        for st in range(3):
            s0, c0 = sc[st, 0], sc[st, 1]
            for i in range(m):
                out[st, i] = bar[b, i] * (one + amp * (w0 * (s0 * cph[b, i, 0] + c0 * sph[b, i, 0])))
        return
    for i in range(m):
        bi = bar[b, i]
        for st in range(3):
            acc = w0 * (sc[st, 0] * cph[b, i, 0] + sc[st, kk] * sph[b, i, 0])
            for k in range(1, kk):
                acc = acc + weight[b, k] * (sc[st, k] * cph[b, i, k] + sc[st, kk + k] * sph[b, i, k])
            out[st, i] = bi * (one + amp * acc)


def _edge_sums(w: int, lo: Any, hi: Any, ne1: Any, zslot: Any, zin: Array, be: Array, col: Array,
               xi_dir: Array, unit_xi: bool) -> tuple[Any, Any]:
    """One agent's neighbour sums ``sum_e be[e] zin[2 col[e]]``, ``sum_e xi[e] zin[2 col[e] + 1]``
    over its edges ``lo..hi-1`` (``hi > lo``), in edge order. The first ``w`` slots take no branch
    on the degree: a slot past ``hi`` reads the zero at ``zslot`` (adds ``+-0``: the same value)
    with the coefficient of edge ``min(e, ne1)`` (finite); the edges past ``w`` run in a loop. A
    loop over a varying degree mispredicts its exit once per agent (~15 cycles) when the graph is
    too large for the branch predictor to learn its degrees; :func:`pad_width` picks ``w`` (the
    measurements are at its constants). Called with a literal ``w``, its slots unroll."""
    one = np.uint64(1)
    j = np.uint64(col[lo])
    ax = be[lo] * zin[j + j]
    ar = zin[j + j + one] if unit_xi else xi_dir[lo] * zin[j + j + one]
    for s in range(1, w):
        e = lo + np.uint64(s)
        ee = min(e, ne1)
        j = np.uint64(col[ee])
        j = j if e < hi else zslot  # a select, no branch
        ax = ax + be[ee] * zin[j + j]
        if unit_xi:  # xi = 1 (the default): the same sums (1 * r_j is exact) without reading xi
            ar = ar + zin[j + j + one]
        else:
            ar = ar + xi_dir[ee] * zin[j + j + one]
    for e in range(lo + np.uint64(w), hi):
        j = np.uint64(col[e])
        ax = ax + be[e] * zin[j + j]
        if unit_xi:
            ar = ar + zin[j + j + one]
        else:
            ar = ar + xi_dir[e] * zin[j + j + one]
    return ax, ar


def _stage(b: int, mode: int, zin: Array, al: Array, be: Array, u: Array, indptr: Array, col: Array,
           xi_dir: Array, xi_diag: Array, unit_xi: bool, z: Array, acc: Array, zo: Array, f: Any, two: Any,
           h6: Any, last: bool, x_out: Array, r_out: Array, w: int) -> None:
    """One RK4 stage of plant and reference model in one pass over the edges: the slopes
    ``kx = -alpha x + sum beta x_j + u``, ``kr = sum xi r_j - xi_ii r`` at the stage input
    ``zin (2 (n + F + 1),)``, folded at once into the running sum ``acc (2 n,)`` ``= k1 + 2 k2 +
    2 k3`` and the next stage input ``zo = z + f k`` (modes 0..2), or, in mode 3, into the new state
    ``z + h/6 (acc + k4)``: into ``x_out[b], r_out[b]`` in the ``last`` substep, else into ``z``
    in place (``z``: the state, the first stage's input; no stage reads ``z`` of another agent
    after the first). The stage arrays interleave plant and reference, ``[x_0, r_0, x_1, r_1,
    ...]`` (one neighbour, one cache line), then the halo, then a zero (:func:`_edge_sums`'s
    ``w`` slots per agent).

    First the halo: the ``F`` far neighbours' values ``zin[col[E + k]]`` copied to
    ``zin[n + k]``, where the edge list reads them (:func:`halo_columns`). A far neighbour's
    value is a load from anywhere in memory; in this one short loop of independent loads many are
    in flight at once, where the edge loop would wait for each.
    The same values in the same order as the plain edge list: the same sums, bit for bit.

    Indices are unsigned: numba wraps a signed index (``a[-1]``) with three instructions per
    access, a fifth of the step's time (measured, all sizes)."""
    one = np.uint64(1)
    n = np.uint64(acc.shape[0] // 2)
    ne = np.uint64(indptr[n])
    nh = np.uint64(col.shape[0]) - ne
    for k in range(nh):
        j = np.uint64(col[ne + k])
        d = n + k
        zin[d + d] = zin[j + j]
        zin[d + d + one] = zin[j + j + one]
    zslot, ne1 = n + nh, ne - one
    # a literal width: its slots unroll (a runtime width costs ~10 %, a choice per agent ~15 %;
    # each literal adds ~2 s to the first compile)
    if w == 4:
        _agents(4, b, mode, n, ne1, zslot, zin, al, be, u, indptr, col, xi_dir, xi_diag, unit_xi, z, acc, zo,
                f, two, h6, last, x_out, r_out)
    elif w == 5:
        _agents(5, b, mode, n, ne1, zslot, zin, al, be, u, indptr, col, xi_dir, xi_diag, unit_xi, z, acc, zo,
                f, two, h6, last, x_out, r_out)
    else:
        _agents(w, b, mode, n, ne1, zslot, zin, al, be, u, indptr, col, xi_dir, xi_diag, unit_xi, z, acc, zo,
                f, two, h6, last, x_out, r_out)


def _agents(w: int, b: int, mode: int, n: Any, ne1: Any, zslot: Any, zin: Array, al: Array, be: Array,
            u: Array, indptr: Array, col: Array, xi_dir: Array, xi_diag: Array, unit_xi: bool, z: Array,
            acc: Array, zo: Array, f: Any, two: Any, h6: Any, last: bool, x_out: Array, r_out: Array) -> None:
    """``_stage``'s pass over the agents, ``w`` edge slots each (:func:`_edge_sums`)."""
    one = np.uint64(1)
    for i in range(n):
        lo, hi = np.uint64(indptr[i]), np.uint64(indptr[i + one])
        ax, ar = _edge_sums(w, lo, hi, ne1, zslot, zin, be, col, xi_dir, unit_xi)
        i2 = i + i
        kx = -al[i] * zin[i2] + ax + u[b, i]
        kr = ar - zin[i2 + one] * xi_diag[i]
        if mode == 0:
            acc[i2] = kx
            acc[i2 + one] = kr
        elif mode < 3:
            acc[i2] = acc[i2] + two * kx
            acc[i2 + one] = acc[i2 + one] + two * kr
        else:
            vx = z[i2] + h6 * (acc[i2] + kx)
            vr = z[i2 + one] + h6 * (acc[i2 + one] + kr)
            if last:
                x_out[b, i] = vx
                r_out[b, i] = vr
            else:
                z[i2] = vx
                z[i2 + one] = vr
            continue
        zo[i2] = z[i2] + f * kx
        zo[i2 + one] = z[i2 + one] + f * kr


def _finite_row(b: int, u: Array) -> bool:
    for i in range(u.shape[1]):
        if not math.isfinite(u[b, i]):
            return False
    return True


def _rk4_layout(n: Any, ncol: Any, ne: Any, kk: Any) -> tuple[Any, ...]:
    """The RK4 scratch row's layout (:func:`rk4_scratch`) for ``n`` agents, ``ncol`` columns
    (:func:`halo_columns`), ``ne`` edges and ``kk`` modes: ``nz`` (agents, halo and the zero: each
    stage array is ``2 nz`` long), the offsets of the second and third stage arrays, the running
    sum, the stage coefficients ``(3, n)``, ``(3, ne)`` and ``(3, 2 kk)``, and the row's length;
    :data:`_GAP` elements between the arrays."""
    nz = n + ncol - ne + 1
    o1 = 2 * nz + _GAP
    o2 = o1 + 2 * nz + _GAP
    o3 = o2 + 2 * nz + _GAP
    o4 = o3 + 2 * n + _GAP
    o5 = o4 + 3 * n + _GAP
    o6 = o5 + 3 * ne + _GAP
    return nz, o1, o2, o3, o4, o5, o6, o6 + 6 * kk


def _rk4_rows(lo: int, hi: int, x: Array, r: Array, u: Array, t: Array, x_out: Array, r_out: Array,
              within: Array, h: float, substeps: int, unit_xi: bool, consts: Array, abar: Array, bbar: Array,
              cpa: Array, spa: Array, cpb: Array, spb: Array, weight: Array, omega: Array, indptr: Array,
              col: Array, xi_dir: Array, xi_diag: Array, scratch: Array) -> int:
    """RK4 step of rows ``lo..hi-1`` into ``x_out, r_out``, ``within[b] = |x_out[b]| <= bound``
    (False for NaN too); returns the number of rows out of bound. ``scratch`` (:func:`rk4_scratch`)
    holds the stage arrays. (Under 30 arguments: CPython passes longer calls as ``*args``, which
    numba cannot inline.)"""
    n = x.shape[1]
    ne = indptr[n]
    kk = omega.shape[1]
    tv = kk > 0
    h2, hh, h6, two, one, amp, bound = (consts[0], consts[1], consts[2], consts[3], consts[4],
                                        consts[5], consts[6])
    w = int(consts[7])  # pad_width
    nz, o1, o2, o3, o4, o5, o6, _ = _rk4_layout(n, col.shape[0], ne, kk)
    z0 = scratch[:2 * nz]  # [x, r] per agent (then the halo, then the zero)
    za = scratch[o1:o1 + 2 * nz]
    zb = scratch[o2:o2 + 2 * nz]
    acc = scratch[o3:o3 + 2 * n]
    al = scratch[o4:o4 + 3 * n].reshape((3, n))
    be = scratch[o5:o5 + 3 * ne].reshape((3, ne))
    sc = scratch[o6:o6 + 6 * kk].reshape((3, 2 * kk))
    for zs in (z0, za, zb):
        zs[2 * nz - 2] = 0.0
        zs[2 * nz - 1] = 0.0
    out_of_bound = 0
    for b in range(lo, hi):
        for i in range(n):  # z0: the row's state, advanced in place
            z0[2 * i] = x[b, i]
            z0[2 * i + 1] = r[b, i]
        tb = t[b]
        for sub in range(substeps):
            if tv:
                _coeff_stages(b, tb, h, omega, weight, abar, cpa, spa, sc, amp, one, al)
                _coeff_stages(b, tb, h, omega, weight, bbar, cpb, spb, sc, amp, one, be)
            # k1 at t (input z0), k2 at t + h/2 (za), k3 at t + h/2 (zb), k4 at t + h (za)
            for s in range(4):
                ci = (s + 1) // 2
                a_s = al[ci] if tv else abar[b]
                b_s = be[ci] if tv else bbar[b]
                zin = z0 if s == 0 else (zb if s == 2 else za)
                zo = zb if s == 1 else za
                f = hh if s == 2 else h2
                _stage(b, s, zin, a_s, b_s, u, indptr, col, xi_dir, xi_diag, unit_xi, z0, acc, zo, f, two, h6,
                       sub == substeps - 1, x_out, r_out, w)
            tb = tb + h
        ok = True
        for i in range(n):
            if not abs(x_out[b, i]) <= bound:  # False for NaN too
                ok = False
        within[b] = ok
        if not ok:
            out_of_bound += 1
    return out_of_bound


def _exact_row(b: int, x: Array, r: Array, u: Array, x_out: Array, r_out: Array, phi: Array, gamma: Array,
               psi_t: Array, bound: Any) -> bool:
    """Zero-order-hold step of row ``b``; returns whether ``|x_out[b]| <= bound``."""
    n = x.shape[1]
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
    return ok


def _rk4_sparse_body(x: Array, r: Array, u: Array, t: Array, x_out: Array, r_out: Array, t_out: Array,
                     within: Array, dt: float, h: float, substeps: int, chunk: int, unit_xi: bool,
                     consts: Array, abar: Array, bbar: Array, cpa: Array, spa: Array, cpb: Array, spb: Array,
                     weight: Array, omega: Array, indptr: Array, col: Array, xi_dir: Array, xi_diag: Array,
                     scratch: Array) -> tuple[int, int]:
    bsz = x.shape[0]
    nchunks = (bsz + chunk - 1) // chunk
    bad_u = 0
    out_of_bound = 0
    for c in prange(nchunks):
        lo, hi = c * chunk, min(bsz, (c + 1) * chunk)
        for b in range(lo, hi):
            if not _finite_row(b, u):
                bad_u += 1
            t_out[b] = t[b] + dt
        out_of_bound += _rk4_rows(lo, hi, x, r, u, t, x_out, r_out, within, h, substeps, unit_xi, consts,
                                  abar, bbar, cpa, spa, cpb, spb, weight, omega, indptr, col, xi_dir, xi_diag,
                                  scratch[c])
    return bad_u, out_of_bound


def _exact_body(x: Array, r: Array, u: Array, t: Array, x_out: Array, r_out: Array, t_out: Array,
                within: Array, dt: float, zoh: Array, psi_t: Array, bound_arr: Array) -> tuple[int, int]:
    phi, gamma = zoh[0], zoh[1]
    bad_u = 0
    out_of_bound = 0
    for b in prange(x.shape[0]):
        t_out[b] = t[b] + dt
        if not _finite_row(b, u):
            bad_u += 1
        ok = _exact_row(b, x, r, u, x_out, r_out, phi, gamma, psi_t, bound_arr[0])
        within[b] = ok
        if not ok:
            out_of_bound += 1
    return bad_u, out_of_bound


def _observation_row(b: int, x: Array, r: Array, table: Array, mask: Array, prev: Array, tf: float,
                     has_prev: bool, has_time: bool, out: Array) -> None:
    """Row ``b`` of :func:`local_observation` (``tf = t / horizon``)."""
    n = x.shape[1]
    d = table.shape[1]
    ip = 3 + 3 * d
    it = ip + 1 if has_prev else ip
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


def _observation_body(x: Array, r: Array, table: Array, mask: Array, prev: Array, t: Array,
                      horizon: float, has_prev: bool, has_time: bool, out: Array) -> None:
    for b in prange(x.shape[0]):
        _observation_row(b, x, r, table, mask, prev, t[b] / horizon if has_time else 0.0, has_prev, has_time,
                         out)


def _clip_body(x: Array, r: Array, bound: float, xc: Array, rc: Array) -> None:
    bsz, n = x.shape
    for b in prange(bsz):
        for i in range(n):
            v = x[b, i]
            xc[b, i] = -bound if v < -bound else (bound if v > bound else v)
            v = r[b, i]
            rc[b, i] = -bound if v < -bound else (bound if v > bound else v)


def _local_reward_body(x: Array, r: Array, a: Array, cost: float, out: Array) -> None:
    bsz, n = x.shape
    for b in prange(bsz):
        for i in range(n):
            e = np.float64(x[b, i]) - np.float64(r[b, i])
            ai = a[b, i]
            out[b, i] = -(e * e) - cost * (ai * ai)


def _row_metrics(b: int, x: Array, r: Array, x0_mean: Array) -> tuple[float, float, float]:
    """Row ``b``: ``||x - mean(x)||``, ``||x - r||``, ``max_i |x_i - x0_mean|`` in float64."""
    n = x.shape[1]
    s = np.float64(0.0)
    for i in range(n):
        s += x[b, i]
    m = s / n
    sd = np.float64(0.0)
    se = np.float64(0.0)
    fe = np.float64(0.0)
    for i in range(n):  # in float64 whatever the state dtype
        xi = np.float64(x[b, i])
        d = xi - m
        e = xi - np.float64(r[b, i])
        f = abs(xi - x0_mean[b, 0])
        sd += d * d
        se += e * e
        if f > fe:
            fe = f
    return math.sqrt(sd), math.sqrt(se), fe


def _metrics_body(x: Array, r: Array, x0_mean: Array, dis: Array, trk: Array, fin: Array) -> None:
    for b in prange(x.shape[0]):
        dis[b], trk[b], fin[b] = _row_metrics(b, x, r, x0_mean)


def _post_row(b: int, x: Array, r: Array, a: Array, x0_mean: Array, bound: float, cost: float, local: bool,
              xc: Array, rc: Array, rew: Array, mets: Array, m0: int) -> None:
    """Row ``b`` of :func:`post_step`; the metrics go to ``mets[m0:m0 + 3, b]``."""
    for i in range(x.shape[1]):
        v = x[b, i]
        xc[b, i] = -bound if v < -bound else (bound if v > bound else v)
        v = r[b, i]
        rc[b, i] = -bound if v < -bound else (bound if v > bound else v)
        if local:
            e = np.float64(xc[b, i]) - np.float64(rc[b, i])
            ai = a[b, i]
            rew[b, i] = -(e * e) - cost * (ai * ai)
    mets[m0, b], mets[m0 + 1, b], mets[m0 + 2, b] = _row_metrics(b, xc, rc, x0_mean)


def _post_step_body(x: Array, r: Array, a: Array, x0_mean: Array, bound: float, cost: float, local: bool,
                    xc: Array, rc: Array, rew: Array, mets: Array) -> None:
    """:func:`_clip_body`, :func:`_local_reward_body` (if ``local``) and :func:`_metrics_body` of the
    clipped state, row by row in one pass (the same operations, so the same values)."""
    for b in prange(x.shape[0]):
        _post_row(b, x, r, a, x0_mean, bound, cost, local, xc, rc, rew, mets, 0)


# ---------------------------------------------------------------------------- fused environment step
# What BatchedConsensusEnv.step + observe do, row by row in one compiled call: the actions clipped
# and scaled, the core step, the step counter, then post_step and the observation of the new state
# (the row helpers above, so the same values). Outputs in blocks and the internal arrays in the
# caller's scratch (numba's dispatch costs ~0.1 us per array argument, numpy ~0.1 us per view and
# ~0.25 us per allocation): see CompiledStep.bind_env.
def _by_row(a: Array, x: Array, rew: Array, obs: Array) -> tuple[Array, Array, Array]:
    """The actions, rewards and observations as ``(B, n)``, ``(B, n)``, ``(B, n, S)`` views of the
    caller's C-contiguous arrays, whatever their shapes (the SB3 adapter's are ``(B n, 1)``,
    ``(B n,)``, ``(B n, S)``: the same memory, so it hands them out without a reshape)."""
    bsz, n = x.shape
    return (a.reshape((bsz, n)), rew.reshape((bsz, n)),
            obs.reshape((bsz, n, obs.size // (bsz * n))))


def _count_non_finite(a: Array) -> int:
    """The number of rows of ``a (B, n)`` with a NaN or +-inf (checked before anything is written)."""
    bad = 0
    for b in range(a.shape[0]):
        if not _finite_row(b, a):
            bad += 1
    return bad


def _act_row(b: int, a: Array, u_max: float, ac: Array, u: Array) -> None:
    """``ac = clip(a, -1, 1)``, ``u = u_max ac`` (rounded to ``u``'s dtype) of a finite row."""
    for i in range(a.shape[1]):
        v = a[b, i]
        v = -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)
        ac[b, i] = v
        u[b, i] = v * u_max


def _env_finish_row(b: int, ok: bool, steps: Array, x_new: Array, r_new: Array, xc: Array, rc: Array,
                    ac: Array, rew: Array, rows: Array, flags: Array, env: Array, x0_mean: Array,
                    table: Array, mask: Array, obs: Array) -> bool:
    """The step counter, :func:`_post_row` and :func:`_observation_row` of row ``b``'s new state
    (``env`` as :meth:`CompiledStep.bind_env`); returns whether the row's episode ended
    (``max_cycles``)."""
    has_prev, has_time = env[5] != 0.0, env[6] != 0.0
    count = steps[b] + 1
    steps[b] = count  # in place
    end = count >= env[3]
    flags[0, b] = ok
    flags[1, b] = False  # terminated: no row diverged (else the caller's guard recomputes)
    flags[2, b] = end
    horizon = env[2]
    _post_row(b, x_new, r_new, ac, x0_mean, env[0], env[1], True, xc, rc, rew, rows, 1)
    tb = rows[0, b]
    tf = (tb if tb < horizon else horizon) / horizon if has_time else 0.0  # np.minimum(t, horizon) / horizon
    _observation_row(b, xc, rc, table, mask, ac, tf, has_prev, has_time, obs)
    return end


def _env_exact_body(a: Array, x: Array, r: Array, t: Array, steps: Array, xr: Array, rew_out: Array,
                    rows: Array, flags: Array, work: Array, ac: Array, dt: float, zoh: Array, psi_t: Array,
                    bound_arr: Array, env: Array, x0_mean: Array, table: Array, mask: Array,
                    obs_out: Array) -> tuple[int, int, int]:
    a, rew, obs = _by_row(a, x, rew_out, obs_out)
    bad_u = _count_non_finite(a)
    if bad_u:
        return bad_u, 0, 0  # nothing written
    x_out, r_out = xr[0], xr[1]  # views taken once
    u, xc, rc = work[0], work[1], work[2]
    phi, gamma = zoh[0], zoh[1]
    u_max, bound = env[4], bound_arr[0]
    out_of_bound = 0
    ended = 0
    for b in prange(x.shape[0]):
        _act_row(b, a, u_max, ac, u)
        rows[0, b] = t[b] + dt
        ok = _exact_row(b, x, r, u, x_out, r_out, phi, gamma, psi_t, bound)
        if not ok:
            out_of_bound += 1
        if _env_finish_row(b, ok, steps, x_out, r_out, xc, rc, ac, rew, rows, flags, env, x0_mean, table,
                           mask, obs):
            ended += 1
    return 0, out_of_bound, ended


def _env_rk4_body(a: Array, x: Array, r: Array, t: Array, steps: Array, xr: Array, rew_out: Array,
                  rows: Array, flags: Array, work: Array, ac: Array, dt: float, h: float, substeps: int,
                  chunk: int, unit_xi: bool, consts: Array, abar: Array, bbar: Array, cpa: Array, spa: Array,
                  cpb: Array, spb: Array, weight: Array, omega: Array, indptr: Array, col: Array,
                  xi_dir: Array, xi_diag: Array, scratch: Array, env: Array, x0_mean: Array, table: Array,
                  mask: Array, obs_out: Array) -> tuple[int, int, int]:
    a, rew, obs = _by_row(a, x, rew_out, obs_out)
    bad_u = _count_non_finite(a)
    if bad_u:
        return bad_u, 0, 0  # nothing written
    bsz = x.shape[0]
    nchunks = (bsz + chunk - 1) // chunk
    out_of_bound = 0
    ended = 0
    x_out, r_out = xr[0], xr[1]  # views taken once
    u, xc, rc = work[0], work[1], work[2]
    within = flags[0]
    u_max = env[4]
    for c in prange(nchunks):
        lo, hi = c * chunk, min(bsz, (c + 1) * chunk)
        for b in range(lo, hi):
            _act_row(b, a, u_max, ac, u)
            rows[0, b] = t[b] + dt
        out_of_bound += _rk4_rows(lo, hi, x, r, u, t, x_out, r_out, within, h, substeps, unit_xi, consts,
                                  abar, bbar, cpa, spa, cpb, spb, weight, omega, indptr, col, xi_dir, xi_diag,
                                  scratch[c])
        for b in range(lo, hi):
            if _env_finish_row(b, within[b], steps, x_out, r_out, xc, rc, ac, rew, rows, flags, env, x0_mean,
                               table, mask, obs):
                ended += 1
    return 0, out_of_bound, ended


_JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
_BODIES = {"rk4_sparse": _rk4_sparse_body, "exact": _exact_body, "observation": _observation_body,
           "clip": _clip_body, "local_reward": _local_reward_body, "metrics": _metrics_body,
           "post_step": _post_step_body, "env_rk4_sparse": _env_rk4_body, "env_exact": _env_exact_body}
#: The helpers the bodies call, inlined by numba (``inline="always"``: each call site specialised;
#: a call of more than 30 arguments is passed as ``*args`` by CPython and cannot be inlined).
_INLINE = ("_coeff_stages", "_edge_sums", "_agents", "_stage", "_row_metrics", "_finite_row", "_rk4_layout",
           "_rk4_rows", "_exact_row", "_observation_row", "_post_row", "_by_row", "_count_non_finite",
           "_act_row", "_env_finish_row")
_compiled: dict[tuple[str, bool], Any] = {}
_serial: dict[str, Any] = {}  # name -> compiled serial body (the per-step lookups)
_parallel: dict[str, Any] = {}


def _jit(name: str, parallel: bool) -> Any:
    """The compiled (lazily, cached on disk) serial or ``prange``-parallel version of a body."""
    fn = (_parallel if parallel else _serial).get(name)
    if fn is None:
        import numba

        g = globals()
        if g["prange"] is range:
            g["prange"] = numba.prange
            for helper in _INLINE:
                g[helper] = numba.njit(inline="always", **_JIT_OPTIONS)(g[helper])
        fn = _compiled[(name, parallel)] = numba.njit(parallel=parallel, **_JIT_OPTIONS)(_BODIES[name])
        (_parallel if parallel else _serial)[name] = fn
    return fn


def num_threads() -> int:
    """Threads the parallel kernels use (numba's pool; 1 without numba)."""
    if not AVAILABLE:
        return 1
    import numba

    return int(numba.get_num_threads())


# ---------------------------------------------------------------------------- public wrappers
StepResult = tuple[Array, Array, Array, Array, int, int]
#: ``xr, rewards, rows, flags, obs``, #rows with a non-finite action, #rows out of bound, #rows
#: whose episode ended (see :meth:`CompiledStep.bind_env`).
EnvStepResult = tuple[Array, Array, Array, Array, Array, int, int, int]
FusedEnvStep = Callable[[Array, Array, Array, Array, Array], EnvStepResult]


class CompiledStep:
    """One core's compiled step, its static arguments bound once (the coefficient arrays it binds
    are read at each call, so rows reset in place are seen).

    ``step(x, r, u, t)`` returns fresh ``x_new, r_new (B, n)``, ``t_new = t + dt (B,)``,
    ``within (B,)`` (``|x_new| <= bound`` and not NaN), the number of rows whose ``u`` was not
    finite and the number of rows out of bound. :meth:`bind_env` gives the environments' whole
    step in the same call. ``scratch``: the array the step writes its stage values to (RK4; one
    call at a time), for the next :func:`prepare_rk4_sparse` of the same core to reuse.
    """

    __slots__ = ("_args", "_fn", "_parallel", "name", "scratch")

    def __init__(self, name: str, parallel: bool, args: tuple[Any, ...],
                 scratch: Array | None = None) -> None:
        self._fn = _jit(name, parallel)
        self._parallel = parallel
        self._args = args
        self.name = name
        self.scratch = scratch

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> StepResult:
        # outputs allocated here: numba boxing returned arrays costs more than np.empty
        out = (np.empty_like(x), np.empty_like(r), np.empty_like(t), np.empty(t.shape, np.bool_))
        if self._parallel:
            import numba

            with numba.parallel_chunksize(1):  # dynamic scheduling: a busy core does not stall the step
                bad, oob = self._fn(x, r, u, t, *out, *self._args)
        else:
            bad, oob = self._fn(x, r, u, t, *out, *self._args)
        return (*out, bad, oob)

    def bind_env(self, *, env: Array, x0_mean: Array, table: Array, mask: Array, obs_size: int,
                 obs_dtype: Any, reward_dtype: Any, work: Array, ac: Array, agent_rows: bool = False
                 ) -> FusedEnvStep:
        """The environments' step in one call, its static arguments bound (``env`` and
        ``x0_mean`` are read at each call, so they may be updated in place):
        ``fused(a, x, r, t, steps)``.

        It does ``ac = clip(a, -1, 1)``, the core step under ``u = u_max ac``, ``steps += 1`` (in
        place), then per row :func:`post_step` (local reward) and :func:`local_observation` of the
        new state, with the same operations as those (so the same values). If an action is NaN or
        +-inf it writes nothing (``steps`` included) and returns the number of such rows.

        Arguments: ``env = [state bound, control cost, horizon, max_cycles, u_max, previous-action
        feature, time feature]`` float64 (the features 1.0 or 0.0: the scalars in one array, as
        numba's dispatch costs as much per scalar argument as per array),
        ``x0_mean (B, 1)``, ``table, mask (n, D)`` and ``obs_size`` as :func:`local_observation`
        (``LocalObservation.size``); the caller's
        scratch, overwritten at each call (so nothing in it may be handed out): ``work (3, B, n)``
        in the state dtype (``u``, ``x_new`` clipped, ``r_new`` clipped), ``ac (B, n)`` float64
        (the clipped actions); per call ``a (B, n)`` real actions (C-contiguous, any real dtype:
        float32 actions are read as they are) and the core's ``x, r, t`` and the step counts
        ``steps (B,)`` int64.

        ``fused`` returns fresh ``xr (2, B, n)`` in the state dtype (``x_new, r_new``), rewards
        ``(B, n)`` in ``reward_dtype`` (computed in float64, then rounded), ``rows (4, B)`` float64
        (``t_new``, disagreement, tracking error, final error), ``flags (3, B)`` (within the bound,
        terminated = False, truncated = ``steps >= max_cycles``), ``obs (B, n, size)``, and the
        numbers of rows with a non-finite action, out of bound and truncated. With ``agent_rows``
        the rewards are ``(B n,)`` and the observations ``(B n, size)`` (one row per agent, the same
        memory order), and ``a`` may be any C-contiguous array of ``B n`` actions (``(B n, 1)``).
        A row out of bound has the post-step values of its unguarded state: the caller guards,
        then recomputes them (and its flags).
        """
        fn = _jit("env_" + self.name, self._parallel)
        static = (work, ac, *self._args, env, x0_mean, table, mask)
        size = int(obs_size)

        def fused(a: Array, x: Array, r: Array, t: Array, steps: Array) -> EnvStepResult:
            bsz, n = x.shape
            xr = np.empty((2, bsz, n), x.dtype)
            rows = np.empty((4, bsz))
            flags = np.empty((3, bsz), np.bool_)
            if agent_rows:
                rew = np.empty(bsz * n, reward_dtype)
                obs = np.empty((bsz * n, size), obs_dtype)
            else:
                rew = np.empty((bsz, n), reward_dtype)
                obs = np.empty((bsz, n, size), obs_dtype)
            bad, oob, ended = fn(a, x, r, t, steps, xr, rew, rows, flags, *static, obs)
            return xr, rew, rows, flags, obs, bad, oob, ended

        if not self._parallel:
            return fused
        import numba

        def fused_parallel(a: Array, x: Array, r: Array, t: Array, steps: Array) -> EnvStepResult:
            with numba.parallel_chunksize(1):  # dynamic scheduling, as __call__
                return fused(a, x, r, t, steps)

        return fused_parallel


#: A neighbour more than this many agents away from its agent is *far*: read through the halo
#: (:func:`halo_columns`). Nearer ones lie within a few cache lines of the agent's own values,
#: which the edge loop streams through anyway.
HALO_REACH = 64
#: No halo when more than this share of the edges is far (a random graph: copying nearly every
#: neighbour's value first costs more than it saves).
HALO_MAX_SHARE = 0.25
#: No halo below this many agents: while the stage arrays fit in the core's L2 cache the far
#: loads are cheap and the copy is pure cost. Measured on the small-world graph of
#: ``consensus-bench --sections core`` (2 MiB of L2): +7 % at 2 10^4 agents, -5 % at 4 10^4,
#: -9 to -15 % at 10^5.
HALO_MIN_AGENTS = 32_768


def halo_columns(n: int, row: Array, col: Array) -> Array:
    """The RK4 kernel's column array ``(E + F,)`` int32 (int64 from ``2**31`` entries) for the CSR
    edge list ``row, col (E,)`` of ``n`` agents (:attr:`Graph.row`, :attr:`Graph.col`): the ``F``
    far edges (``|i - j| >`` :data:`HALO_REACH`), in edge order, read from the halo ``n + k``
    instead of ``j``, and their ``F`` neighbours ``j`` appended; ``F = 0`` (the edge list as it
    is) below :data:`HALO_MIN_AGENTS` agents or when more than :data:`HALO_MAX_SHARE` of the edges
    are far. The kernel copies neighbour ``col[E + k]``'s value into ``n + k`` at the start of
    each stage (see ``_stage``)."""
    ne = col.shape[0]
    far = np.abs(col.astype(np.int64) - row) > HALO_REACH
    nf = int(far.sum())
    if n < HALO_MIN_AGENTS or nf > HALO_MAX_SHARE * ne:
        nf = 0
    dtype = np.int32 if n + ne + nf < 2**31 else np.intp
    out = np.empty(ne + nf, dtype)
    out[:ne] = col
    if nf:
        out[:ne][far] = n + np.arange(nf)
        out[ne:] = col[far]
    return out


#: :func:`pad_width`'s share: pad when more than this share of the agents has a degree other than
#: the commonest (else the degree loop's exit is predicted), to the fewest slots that leave at most
#: this share with more neighbours than slots. A slot past an agent's degree costs ~1 ns, an agent
#: with more neighbours than slots runs the loop whose exit mispredicts (~5 ns). Measured on the
#: small-world graph of ``consensus-bench --sections core`` (degrees 3: 15 %, 4: 69 %, 5+: 15 %),
#: time per step against one slot: 5 slots -16 % at 10^4 agents, -17 % at 10^5; 4 slots -12 %,
#: -14 %; 6 slots +1 %, -1 %; on its ring lattice (every degree 4) 4 slots the same as one.
PAD_MAX_OVERFLOW = 0.125
#: No padding below this many agents: the branch predictor learns the degrees of a small graph
#: (the same sequence at every stage), and the slots are pure cost (small-world graph, 5 slots
#: against one: +14 % at 1000 agents, +15 % at 2000, -10 % at 4000, -16 % at 8000).
PAD_MIN_AGENTS = 3000
#: The widest :func:`pad_width`: beyond it the slots cost more than a mispredicted exit saves.
PAD_MAX_WIDTH = 8


def pad_width(indptr: Array) -> int:
    """The RK4 kernel's edge slots per agent (``_edge_sums``) for the CSR ``indptr (n + 1,)``: 1 (the
    plain loop) below :data:`PAD_MIN_AGENTS` agents or when at most :data:`PAD_MAX_OVERFLOW` of
    the agents have a degree other than the commonest; else the smallest ``w <=``
    :data:`PAD_MAX_WIDTH` that leaves at most that share of the agents with a degree above ``w``."""
    deg = np.diff(np.asarray(indptr))
    n = deg.shape[0]
    if n < PAD_MIN_AGENTS:
        return 1
    counts = np.bincount(deg)  # agents per degree
    if n - counts.max() <= PAD_MAX_OVERFLOW * n:
        return 1
    over = n - np.cumsum(counts)[:PAD_MAX_WIDTH]  # over[w]: agents of degree above w
    fits = np.flatnonzero(over <= PAD_MAX_OVERFLOW * n)
    return int(fits[0]) if fits.size else PAD_MAX_WIDTH


_RK4_LAYOUT = _rk4_layout  # the plain function (:func:`_jit` swaps the global for the compiled one)

#: Elements between the RK4 scratch's arrays: their rows then do not sit at the same address
#: modulo 4 KiB (the loads of one stage would wait on the stores of another: "4K aliasing").
_GAP = 24


def rk4_scratch(chunks: int, n: int, ncol: int, ne: int, modes: int, dtype: Any,
                out: Array | None = None) -> Array:
    """The RK4 kernel's scratch ``(chunks, L)`` (one row per chunk of environment rows run in
    parallel): three stage arrays ``(2 (n + F + 1),)`` (``F = ncol - ne`` the halo, then a zero), the
    running sum ``(2 n,)``, the stage coefficients ``(3, n)``, ``(3, ne)``, ``(3, 2 modes)``, :data:`_GAP`
    apart (``_rk4_layout``); ``out`` when it has that shape and dtype."""
    size = _RK4_LAYOUT(n, ncol, ne, modes)[-1]
    if out is not None and out.shape == (chunks, size) and out.dtype == np.dtype(dtype):
        return out
    return np.empty((chunks, size), dtype)


def prepare_rk4_sparse(batch: int, dt: float, substeps: int, *, dtype: Any, amplitude: float, bound: float,
                       abar: Array, bbar: Array, cpa: Array, spa: Array, cpb: Array, spb: Array,
                       weight: Array, omega: Array, indptr: Array, col: Array, xi_dir: Array,
                       xi_diag: Array, pad: int, scratch: Array | None = None) -> CompiledStep:
    """The compiled RK4 step of one core (a :class:`CompiledStep`).

    Shapes: ``x, r, u, abar (B, n)``, ``t (B,)`` float64, ``bbar (B, E)``, ``cpa, spa (B, n, K)``
    and ``cpb, spb (B, E, K)`` the cosines and sines of the phases, ``weight (B, K)``,
    ``omega (B, K)`` float64 (``K = 0``: constant coefficients), ``indptr (n + 1,)`` and
    ``col (E + F,)`` int32 or int64 (:func:`halo_columns` of the edge list), ``xi_dir (E,)``,
    ``xi_diag (n,)``; float arrays C-contiguous in ``dtype`` except ``t``, ``omega``. ``substeps``
    substeps of ``h = dt / substeps``. ``pad``: the edge slots per agent (:func:`pad_width` of
    ``indptr``). ``scratch``: a previous :func:`rk4_scratch` to reuse (the step writes it: one call
    at a time per scratch).
    """
    h = dt / substeps
    n, ne = abar.shape[1], xi_dir.shape[0]
    consts = np.array([0.5 * h, h, h / 6.0, 2.0, 1.0, amplitude, bound, pad], dtype=dtype)
    parallel = batch > 1 and batch * (n + ne) * substeps >= PARALLEL_MIN_WORK
    chunk = max(1, -(-batch // (8 * num_threads()))) if parallel else batch
    head = (float(dt), float(h), int(substeps), int(chunk), bool(np.all(xi_dir == 1.0)), consts)
    work = rk4_scratch(-(-batch // chunk), n, col.shape[0], ne, omega.shape[1], dtype, scratch)
    tail = (abar, bbar, cpa, spa, cpb, spb, weight, omega, indptr, col, xi_dir, xi_diag, work)
    return CompiledStep("rk4_sparse", parallel, head + tail, work)


def prepare_exact(batch: int, dt: float, *, zoh: Array, psi_t: Array, bound: float) -> CompiledStep:
    """The compiled zero-order-hold step ``x+ = Phi x + Gamma u`` (``zoh = [Phi, Gamma] (2, B, n, n)``,
    read at each call), ``r+ = r psi_t`` (``psi_t (n, n)``) of one core (a :class:`CompiledStep`)."""
    n = psi_t.shape[0]
    parallel = batch > 1 and batch * n * n >= PARALLEL_MIN_WORK
    return CompiledStep("exact", parallel, (float(dt), zoh, psi_t, np.array([bound], dtype=zoh.dtype)))


_NO_ROWS = np.zeros((1, 1))
_NO_T = np.zeros(1)


def local_observation(x: Array, r: Array, table: Array, mask: Array, out: Array, *,
                      prev_action: Array | None = None, t: Array | None = None,
                      horizon: float = 1.0) -> Array:
    """Fill ``out (B, n, size)`` with the local observations (layout of
    :class:`~consensus_env.observations.LocalObservation`) and return it. ``table, mask (n, D)``
    are the padded neighbour table (padding pointing at any valid agent) and the static mask."""
    prev = _NO_ROWS if prev_action is None else prev_action
    _elementwise("observation", out.size)(x, r, table, mask, prev, _NO_T if t is None else t, float(horizon),
                                          prev_action is not None, t is not None, out)
    return out


def _elementwise_parallel(size: int) -> bool:
    return size >= 4 * PARALLEL_MIN_WORK


def _elementwise(name: str, size: int) -> Any:
    fn = _serial.get(name) if size < 4 * PARALLEL_MIN_WORK else None
    return fn if fn is not None else _jit(name, _elementwise_parallel(size))


def clip_states(x: Array, r: Array, bound: float) -> tuple[Array, Array]:
    """``clip(x, -bound, bound)``, ``clip(r, -bound, bound)`` (``(B, n)`` each) in one pass."""
    xc, rc = np.empty_like(x), np.empty_like(r)
    _elementwise("clip", x.size)(x, r, float(bound), xc, rc)
    return xc, rc


def local_reward(x: Array, r: Array, a: Array, control_cost: float) -> Array:
    """``-(x - r)^2 - c a^2`` in float64, ``(B, n)`` (:func:`consensus_env.rewards.local_reward`)."""
    out = np.empty(x.shape, np.float64)
    _elementwise("local_reward", x.size)(x, r, a, float(control_cost), out)
    return out


def consensus_metrics(x: Array, r: Array, x0_mean: Array) -> tuple[Array, Array, Array]:
    """Per row of ``x, r (B, n)``, ``x0_mean (B, 1)``: ``||x - mean(x)||``, ``||x - r||`` and
    ``max_i |x_i - x0_mean|``, each ``(B,)`` float64 (sums in agent order)."""
    bsz = x.shape[0]
    dis, trk, fin = np.empty(bsz), np.empty(bsz), np.empty(bsz)
    _elementwise("metrics", x.size)(x, r, x0_mean, dis, trk, fin)
    return dis, trk, fin


def post_step(x: Array, r: Array, a: Array, x0_mean: Array, bound: float, control_cost: float,
              local: bool = True) -> tuple[Array, Array, Array, Array, Array, Array]:
    """One pass after a core step: :func:`clip_states` of ``x, r (B, n)``, the :func:`local_reward`
    of the clipped state under actions ``a (B, n)`` (when ``local``; else the returned rewards are
    undefined) and its :func:`consensus_metrics`; returns ``xc, rc, rewards, disagreement,
    tracking_error, final_error``, with the values of those functions."""
    xc, rc, rew = np.empty_like(x), np.empty_like(r), np.empty(x.shape, np.float64)
    mets = np.empty((3, x.shape[0]))
    _elementwise("post_step", x.size)(x, r, a, x0_mean, float(bound), float(control_cost), bool(local),
                                      xc, rc, rew, mets)
    return xc, rc, rew, mets[0], mets[1], mets[2]
