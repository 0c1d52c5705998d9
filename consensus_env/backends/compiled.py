"""The compiled backend's kernels (numba): the source of :mod:`consensus_env.backends.numba`,
imported (and numba with it) when a compiled step is first prepared.

Every helper is compiled where it is defined (``@inline``: inlined into each body that calls it,
each call site specialised), so a fused body and the separate ones run the same operations in
the same order (the same values, bit for bit: tested) and the bodies call compiled functions by
their own names. :func:`compile_kernel` compiles a body serial or ``prange``-parallel (cached on
disk). Inside, the arrays travel in groups (:class:`Coefficients`, :class:`EdgeList`,
:class:`RK4Constants`, :class:`EnvArrays`); the entry points take them flat (numba's dispatch
checks every argument's type on every call, a tuple at several times the cost of an array).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from consensus_env.backends.base import EnvConstants

Array = NDArray[Any]

_JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
#: A helper compiled to be inlined into the bodies that call it.
inline = numba.njit(inline="always", **_JIT_OPTIONS)
prange = numba.prange


# ---------------------------------------------------------------------------- argument groups
class Coefficients(NamedTuple):
    """A core's coefficient arrays (:class:`~consensus_env.coefficients.CoefficientBatch`):
    ``abar (B, n)``, ``bbar (B, E)`` (with lost links: times the link state), the cosines and
    sines of the phases ``cpa, spa (B, n, K)``, ``cpb, spb (B, E, K)``, ``weight (B, K)``,
    ``omega (B, K)`` float64 (``K = 0``: constant coefficients)."""

    abar: Array
    bbar: Array
    cpa: Array
    spa: Array
    cpb: Array
    spb: Array
    weight: Array
    omega: Array


class EdgeList(NamedTuple):
    """The RK4 kernel's graph: CSR offsets ``indptr (n + 1,)``, columns ``col (E + F,)``
    (:func:`~.numba.halo_columns`), reference weights per directed edge ``xi_dir (E,)`` and their row sums
    ``xi_diag (n,)``."""

    indptr: Array
    col: Array
    xi_dir: Array
    xi_diag: Array


class RK4Constants(NamedTuple):
    """The RK4 step's scalars: ``dt``, ``h = dt / substeps``, ``substeps``, the rows per parallel
    ``chunk``, ``unit_xi`` (every ``xi = 1``) and ``consts = [h/2, h, h/6, 2, 1, amplitude, bound,
    pad width]`` in the state dtype. The compiled entry points take the first five as one float64
    array ``[dt, h, substeps, chunk, unit_xi]`` (:func:`_rk4_constants`: one argument to dispatch,
    not five; the counts are exact in float64)."""

    dt: float
    h: float
    substeps: int
    chunk: int
    unit_xi: bool
    consts: Array


class EnvArrays(NamedTuple):
    """An environment's arrays for the fused step: ``env``, its
    :class:`~consensus_env.backends.base.EnvConstants` as one float64 array in field order
    (numba's dispatch costs as much per scalar as per array; :func:`_env_constants` reads it back
    by name), ``x0_mean (B, 1)``, the padded neighbour table and static mask ``table, mask (n, D)``
    (read at each call: updated in place)."""

    env: Array
    x0_mean: Array
    table: Array
    mask: Array


# ---------------------------------------------------------------------------- kernel bodies
# The helpers (``@inline``) are compiled where they are defined; the bodies (plain functions until
# :func:`compile_kernel`) call them by name.


@inline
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


@inline
def _edge_sums(w: int, lo: Any, hi: Any, ne1: Any, zslot: Any, zin: Array, be: Array, edges: EdgeList,
               unit_xi: bool) -> tuple[Any, Any]:
    """One agent's neighbour sums ``sum_e be[e] zin[2 col[e]]``, ``sum_e xi[e] zin[2 col[e] + 1]``
    over its edges ``lo..hi-1`` (``hi > lo``), in edge order. The first ``w`` slots take no branch
    on the degree: a slot past ``hi`` reads the zero at ``zslot`` (adds ``+-0``: the same value)
    with the coefficient of edge ``min(e, ne1)`` (finite); the edges past ``w`` run in a loop. A
    loop over a varying degree mispredicts its exit once per agent when the graph is too large
    for the branch predictor to learn its degrees; :func:`~.numba.pad_width` picks ``w``. Called with a
    literal ``w``, its slots unroll."""
    col, xi_dir = edges.col, edges.xi_dir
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


@inline
def _stage(b: int, mode: int, zin: Array, al: Array, be: Array, u: Array, edges: EdgeList, unit_xi: bool,
           run: tuple[Array, Array, Array], f: Any, two: Any, h6: Any, last: bool, out: tuple[Array, Array],
           w: int) -> None:
    """One RK4 stage of plant and reference model in one pass over the edges: the slopes
    ``kx = -alpha x + sum beta x_j + u``, ``kr = sum xi r_j - xi_ii r`` at the stage input
    ``zin (2 (n + F + 1),)``, folded at once (``run = (z, acc, zo)``) into the running sum
    ``acc (2 n,)`` ``= k1 + 2 k2 + 2 k3`` and the next stage input ``zo = z + f k`` (modes 0..2),
    or, in mode 3, into the new state ``z + h/6 (acc + k4)``: into ``out = (x_out, r_out)`` row
    ``b`` in the ``last`` substep, else into ``z`` in place (``z``: the state, the first stage's
    input; no stage reads ``z`` of another agent after the first). The stage arrays interleave
    plant and reference, ``[x_0, r_0, x_1, r_1, ...]`` (one neighbour, one cache line), then the
    halo, then a zero (:func:`_edge_sums`'s ``w`` slots per agent).

    First the halo: the ``F`` far neighbours' values ``zin[col[E + k]]`` copied to
    ``zin[n + k]``, where the edge list reads them (:func:`~.numba.halo_columns`). A far neighbour's
    value is a load from anywhere in memory; in this one short loop of independent loads many are
    in flight at once, where the edge loop would wait for each.
    The same values in the same order as the plain edge list: the same sums, bit for bit.

    Indices are unsigned: numba wraps a signed index (``a[-1]``) with three instructions per
    access, which costs a large share of the step's time."""
    indptr, col = edges.indptr, edges.col
    one = np.uint64(1)
    n = np.uint64(run[1].shape[0] // 2)
    ne = np.uint64(indptr[n])
    nh = np.uint64(col.shape[0]) - ne
    for k in range(nh):
        j = np.uint64(col[ne + k])
        d = n + k
        zin[d + d] = zin[j + j]
        zin[d + d + one] = zin[j + j + one]
    zslot, ne1 = n + nh, ne - one
    # a literal width: its slots unroll (a runtime width or a choice per agent costs more than
    # it saves; each literal adds to the first compile)
    if w == 4:
        _agents(4, b, mode, n, ne1, zslot, zin, al, be, u, edges, unit_xi, run, f, two, h6, last, out)
    elif w == 5:
        _agents(5, b, mode, n, ne1, zslot, zin, al, be, u, edges, unit_xi, run, f, two, h6, last, out)
    else:
        _agents(w, b, mode, n, ne1, zslot, zin, al, be, u, edges, unit_xi, run, f, two, h6, last, out)


@inline
def _agents(w: int, b: int, mode: int, n: Any, ne1: Any, zslot: Any, zin: Array, al: Array, be: Array,
            u: Array, edges: EdgeList, unit_xi: bool, run: tuple[Array, Array, Array], f: Any, two: Any,
            h6: Any, last: bool, out: tuple[Array, Array]) -> None:
    """``_stage``'s pass over the agents, ``w`` edge slots each (:func:`_edge_sums`)."""
    indptr, xi_diag = edges.indptr, edges.xi_diag
    z, acc, zo = run
    x_out, r_out = out
    one = np.uint64(1)
    for i in range(n):
        lo, hi = np.uint64(indptr[i]), np.uint64(indptr[i + one])
        ax, ar = _edge_sums(w, lo, hi, ne1, zslot, zin, be, edges, unit_xi)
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


@inline
def _finite_row(b: int, u: Array) -> bool:
    for i in range(u.shape[1]):
        if not math.isfinite(u[b, i]):
            return False
    return True


#: Elements between the RK4 scratch's arrays: their rows then do not sit at the same address
#: modulo 4 KiB (the loads of one stage would wait on the stores of another: "4K aliasing").
_GAP = 24


def rk4_layout(n: Any, ncol: Any, ne: Any, kk: Any) -> tuple[Any, ...]:
    """The RK4 scratch row's layout (:func:`~consensus_env.backends.numba.rk4_scratch`) for ``n``
    agents, ``ncol`` columns (:func:`~consensus_env.backends.numba.halo_columns`), ``ne`` edges
    and ``kk`` modes: ``nz`` (agents, halo and the zero: each stage array is ``2 nz`` long), the
    offsets of the second and third stage arrays, the running sum, the stage coefficients
    ``(3, n)``, ``(3, ne)`` and ``(3, 2 kk)``, and the row's length; :data:`_GAP` elements between
    the arrays."""
    nz = n + ncol - ne + 1
    o1 = 2 * nz + _GAP
    o2 = o1 + 2 * nz + _GAP
    o3 = o2 + 2 * nz + _GAP
    o4 = o3 + 2 * n + _GAP
    o5 = o4 + 3 * n + _GAP
    o6 = o5 + 3 * ne + _GAP
    return nz, o1, o2, o3, o4, o5, o6, o6 + 6 * kk


_rk4_layout = inline(rk4_layout)


@inline
def _rk4_rows(lo: int, hi: int, x: Array, r: Array, u: Array, t: Array, out: tuple[Array, Array],
              within: Array, step: RK4Constants, co: Coefficients, edges: EdgeList, scratch: Array) -> int:
    """RK4 step of rows ``lo..hi-1`` into ``out = (x_out, r_out)``, ``within[b] = |x_out[b]| <=
    bound`` (False for NaN too); returns the number of rows out of bound. ``scratch``
    (:func:`~.numba.rk4_scratch`) holds the stage arrays."""
    n = x.shape[1]
    ne = edges.indptr[n]
    kk = co.omega.shape[1]
    tv = kk > 0
    h, substeps, unit_xi, consts = step.h, step.substeps, step.unit_xi, step.consts
    h2, hh, h6, two, one, amp, bound = (consts[0], consts[1], consts[2], consts[3], consts[4],
                                        consts[5], consts[6])
    w = int(consts[7])  # pad_width
    nz, o1, o2, o3, o4, o5, o6, _ = _rk4_layout(n, edges.col.shape[0], ne, kk)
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
    x_out = out[0]
    out_of_bound = 0
    for b in range(lo, hi):
        for i in range(n):  # z0: the row's state, advanced in place
            z0[2 * i] = x[b, i]
            z0[2 * i + 1] = r[b, i]
        tb = t[b]
        for sub in range(substeps):
            if tv:
                _coeff_stages(b, tb, h, co.omega, co.weight, co.abar, co.cpa, co.spa, sc, amp, one, al)
                _coeff_stages(b, tb, h, co.omega, co.weight, co.bbar, co.cpb, co.spb, sc, amp, one, be)
            # k1 at t (input z0), k2 at t + h/2 (za), k3 at t + h/2 (zb), k4 at t + h (za)
            for s in range(4):
                ci = (s + 1) // 2
                a_s = al[ci] if tv else co.abar[b]
                b_s = be[ci] if tv else co.bbar[b]
                zin = z0 if s == 0 else (zb if s == 2 else za)
                zo = zb if s == 1 else za
                f = hh if s == 2 else h2
                _stage(b, s, zin, a_s, b_s, u, edges, unit_xi, (z0, acc, zo), f, two, h6, sub == substeps - 1,
                       out, w)
            tb = tb + h
        ok = True
        for i in range(n):
            if not abs(x_out[b, i]) <= bound:  # False for NaN too
                ok = False
        within[b] = ok
        if not ok:
            out_of_bound += 1
    return out_of_bound


@inline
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


@inline
def _rk4_constants(scalars: Array, consts: Array) -> RK4Constants:
    """:class:`RK4Constants` from the entry points' ``scalars = [dt, h, substeps, chunk, unit_xi]``."""
    return RK4Constants(scalars[0], scalars[1], int(scalars[2]), int(scalars[3]), scalars[4] != 0.0, consts)


def _rk4_sparse_body(x: Array, r: Array, u: Array, t: Array, x_out: Array, r_out: Array, t_out: Array,
                     within: Array, scalars: Array, consts: Array, abar: Array, bbar: Array, cpa: Array,
                     spa: Array, cpb: Array, spb: Array, weight: Array, omega: Array, indptr: Array,
                     col: Array, xi_dir: Array, xi_diag: Array, scratch: Array) -> tuple[int, int]:
    step = _rk4_constants(scalars, consts)
    dt, chunk = step.dt, step.chunk
    co = Coefficients(abar, bbar, cpa, spa, cpb, spb, weight, omega)
    edges = EdgeList(indptr, col, xi_dir, xi_diag)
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
        out_of_bound += _rk4_rows(lo, hi, x, r, u, t, (x_out, r_out), within, step, co, edges, scratch[c])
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


@inline
def _observation_row(b: int, x: Array, r: Array, table: Array, mask: Array, prev: Array, tf: float,
                     has_prev: bool, has_time: bool, out: Array) -> None:
    """Row ``b`` of :func:`~.numba.observe` (``tf = t / horizon``)."""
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


@inline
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


@inline
def _post_row(b: int, x: Array, r: Array, a: Array, x0_mean: Array, bound: float, cost: float, local: bool,
              xc: Array, rc: Array, rew: Array, mets: Array, m0: int) -> None:
    """Row ``b`` of :func:`~.numba.post_step`; the metrics go to ``mets[m0:m0 + 3, b]``."""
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
    """The clipped state, the local reward (if ``local``) and the metrics of the clipped state,
    row by row in one pass."""
    for b in prange(x.shape[0]):
        _post_row(b, x, r, a, x0_mean, bound, cost, local, xc, rc, rew, mets, 0)


# ---------------------------------------------------------------------------- fused environment step
# What the engine's composed step (core step, post_step, observe) does, row by row in one compiled
# call: the actions clipped and scaled, the core step, the step counter, then the post-step pass
# and the observation of the new state (the row helpers above, so the same values). Outputs in
# blocks and the internal arrays in the step's scratch (numba's dispatch costs grow with the number
# of arguments, numpy's with the number of views and allocations): see FusedEnvStep.
@inline
def _env_constants(env: Array) -> EnvConstants:
    """:class:`EnvConstants` from its array (``np.array(constants, float)``: the fields in order)."""
    return EnvConstants(env[0], env[1], env[2], env[3], env[4], env[5] != 0.0, env[6] != 0.0)


@inline
def _by_row(a: Array, x: Array, rew: Array, obs: Array) -> tuple[Array, Array, Array]:
    """The actions, rewards and observations as ``(B, n)``, ``(B, n)``, ``(B, n, S)`` views of the
    caller's C-contiguous arrays, whatever their shapes (the SB3 adapter's are ``(B n, 1)``,
    ``(B n,)``, ``(B n, S)``: the same memory, so it hands them out without a reshape)."""
    bsz, n = x.shape
    return (a.reshape((bsz, n)), rew.reshape((bsz, n)),
            obs.reshape((bsz, n, obs.size // (bsz * n))))


@inline
def _count_non_finite(a: Array) -> int:
    """The number of rows of ``a (B, n)`` with a NaN or +-inf (checked before anything is written)."""
    bad = 0
    for b in range(a.shape[0]):
        if not _finite_row(b, a):
            bad += 1
    return bad


@inline
def _act_row(b: int, a: Array, u_max: float, ac: Array, u: Array) -> None:
    """``ac = clip(a, -1, 1)``, ``u = u_max ac`` (rounded to ``u``'s dtype) of a finite row."""
    for i in range(a.shape[1]):
        v = a[b, i]
        v = -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)
        ac[b, i] = v
        u[b, i] = v * u_max


@inline
def _env_finish_row(b: int, ok: bool, steps: Array, x_new: Array, r_new: Array, xc: Array, rc: Array,
                    ac: Array, rew: Array, rows: Array, flags: Array, ea: EnvArrays, obs: Array) -> bool:
    """The step counter, :func:`_post_row` and :func:`_observation_row` of row ``b``'s new state
    (``ea`` as :class:`EnvArrays`); returns whether the row's episode ended (``max_cycles``)."""
    env = _env_constants(ea.env)
    count = steps[b] + 1
    steps[b] = count  # in place
    end = count >= env.max_cycles
    flags[0, b] = ok
    flags[1, b] = False  # terminated: no row diverged (else the caller's guard recomputes)
    flags[2, b] = end
    horizon = env.horizon
    _post_row(b, x_new, r_new, ac, ea.x0_mean, env.state_bound, env.control_cost, True, xc, rc, rew, rows,
              1)
    tb = rows[0, b]
    has_time = env.time_feature
    tf = (tb if tb < horizon else horizon) / horizon if has_time else 0.0  # np.minimum(t, horizon) / horizon
    _observation_row(b, xc, rc, ea.table, ea.mask, ac, tf, env.prev_action, has_time, obs)
    return end


def _env_exact_body(a: Array, x: Array, r: Array, t: Array, steps: Array, xr: Array, rew_out: Array,
                    rows: Array, flags: Array, work: Array, ac: Array, dt: float, zoh: Array, psi_t: Array,
                    bound_arr: Array, env: Array, x0_mean: Array, table: Array, mask: Array,
                    obs_out: Array) -> tuple[int, int, int]:
    a, rew, obs = _by_row(a, x, rew_out, obs_out)
    bad_u = _count_non_finite(a)
    if bad_u:
        return bad_u, 0, 0  # nothing written
    ea = EnvArrays(env, x0_mean, table, mask)
    x_out, r_out = xr[0], xr[1]  # views taken once
    u, xc, rc = work[0], work[1], work[2]
    phi, gamma = zoh[0], zoh[1]
    u_max, bound = _env_constants(env).u_max, bound_arr[0]
    out_of_bound = 0
    ended = 0
    for b in prange(x.shape[0]):
        _act_row(b, a, u_max, ac, u)
        rows[0, b] = t[b] + dt
        ok = _exact_row(b, x, r, u, x_out, r_out, phi, gamma, psi_t, bound)
        if not ok:
            out_of_bound += 1
        if _env_finish_row(b, ok, steps, x_out, r_out, xc, rc, ac, rew, rows, flags, ea, obs):
            ended += 1
    return 0, out_of_bound, ended


def _env_rk4_body(a: Array, x: Array, r: Array, t: Array, steps: Array, xr: Array, rew_out: Array,
                  rows: Array, flags: Array, work: Array, ac: Array, scalars: Array, consts: Array,
                  abar: Array, bbar: Array, cpa: Array, spa: Array, cpb: Array, spb: Array, weight: Array,
                  omega: Array, indptr: Array, col: Array, xi_dir: Array, xi_diag: Array, scratch: Array,
                  env: Array, x0_mean: Array, table: Array, mask: Array, obs_out: Array
                  ) -> tuple[int, int, int]:
    a, rew, obs = _by_row(a, x, rew_out, obs_out)
    bad_u = _count_non_finite(a)
    if bad_u:
        return bad_u, 0, 0  # nothing written
    step = _rk4_constants(scalars, consts)
    dt, chunk = step.dt, step.chunk
    co = Coefficients(abar, bbar, cpa, spa, cpb, spb, weight, omega)
    edges = EdgeList(indptr, col, xi_dir, xi_diag)
    ea = EnvArrays(env, x0_mean, table, mask)
    bsz = x.shape[0]
    nchunks = (bsz + chunk - 1) // chunk
    out_of_bound = 0
    ended = 0
    x_out, r_out = xr[0], xr[1]  # views taken once
    u, xc, rc = work[0], work[1], work[2]
    within = flags[0]
    u_max = _env_constants(env).u_max
    for c in prange(nchunks):
        lo, hi = c * chunk, min(bsz, (c + 1) * chunk)
        for b in range(lo, hi):
            _act_row(b, a, u_max, ac, u)
            rows[0, b] = t[b] + dt
        out_of_bound += _rk4_rows(lo, hi, x, r, u, t, (x_out, r_out), within, step, co, edges, scratch[c])
        for b in range(lo, hi):
            if _env_finish_row(b, within[b], steps, x_out, r_out, xc, rc, ac, rew, rows, flags, ea, obs):
                ended += 1
    return 0, out_of_bound, ended


#: The bodies :func:`compile_kernel` compiles, by name.
BODIES = {"rk4_sparse": _rk4_sparse_body, "exact": _exact_body, "observation": _observation_body,
          "post_step": _post_step_body, "env_rk4_sparse": _env_rk4_body, "env_exact": _env_exact_body}


def compile_kernel(name: str, parallel: bool) -> Any:
    """The body ``name`` (:data:`BODIES`) compiled serial or ``prange``-parallel (compiled on its
    first call, or loaded from the disk cache)."""
    return numba.njit(parallel=parallel, **_JIT_OPTIONS)(BODIES[name])
