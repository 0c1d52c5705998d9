"""The compiled backend (numba, an optional dependency): the reference's operations, one pass per row.

numba is optional (``pip install consensus_env[fast]``). Without it, or with the environment
variable ``CONSENSUS_ENV_NUMBA=0``, :data:`AVAILABLE` is False and
:func:`consensus_env.backends.get_backend` gives the numpy reference instead.

What is compiled (each row of a batch by the same sequential code, so row ``b``'s result never
depends on the batch size ``B``; large batches run rows in parallel with ``prange``):

* the core's step (:func:`bind_core`): the zero-order-hold step ``x+ = Phi x + Gamma u``,
  ``r+ = Psi r``, or one RK4 step of plant and reference model fused on the edge list (CSR), the
  time-varying coefficients evaluated at the stage times inside the kernel from the
  ``cos(phase)``, ``sin(phase)`` stored at reset; cost linear in edges;
* :func:`post_step`: the clipped state, the local reward and the consensus metrics in one pass
  (mirroring :func:`consensus_env.observations.clip_state`, :func:`consensus_env.rewards.local_reward`
  and :mod:`consensus_env.metrics`), and :func:`observe` (:class:`LocalObservation`'s layout);
* :func:`bind_env`: an environment's whole step in one call: the actions, the core step, the step
  counter, the post-step pass and the observations, row by row, from the same row helpers.

The row helpers (``_exact_row``, ``_rk4_rows``, ``_post_row``, ``_observation_row``, ...) are
inlined into every body that calls them, so a fused body and the separate ones run the same
operations in the same order: the same values, bit for bit (tested). Inside the kernels the
arrays travel in groups (:class:`Coefficients`, :class:`EdgeList`, :class:`RK4Constants`); the
compiled entry points take them flat, because numba's dispatch checks the type of every
argument on every call, a tuple at several times the cost of an array. At ``B = 1`` a numpy
step is dozens of small array operations, so the compiled step wins by its lower call overhead;
at large ``B`` the fused RK4 reads each row's state and coefficients once per step instead of
once per array operation.

numba compiles each kernel on first use (seconds per specialisation) and caches it on disk next
to this module (``cache=True``). The kernels write only into the fresh output arrays they are
given (the fused step also into its own scratch and the step counter, in place), and report
whether the input (``u``, or the actions) was finite, so the caller can raise before committing
any state (the fused step checks the actions before it writes anything).
"""

from __future__ import annotations

import importlib.util
import math
import os
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from consensus_env.backends import numpy as reference
from consensus_env.backends.base import CoreStepOutput, PostStep, StepMetrics, StepOutput

if TYPE_CHECKING:
    from consensus_env.observations import LocalObservation

name = "numba"

HAVE_NUMBA: bool = importlib.util.find_spec("numba") is not None  # imported lazily, on first use

#: True when the compiled kernels can be used (numba installed and not disabled).
AVAILABLE: bool = HAVE_NUMBA and os.environ.get("CONSENSUS_ENV_NUMBA", "1") != "0"

#: Batches with less work than this many row-edges (``B * (n + E) * substeps``) per step run
#: serially: below it, waking the thread pool costs more than it saves.
PARALLEL_MIN_WORK = 30_000

Array = NDArray[Any]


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
    (:func:`halo_columns`), reference weights per directed edge ``xi_dir (E,)`` and their row sums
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
    """An environment's arrays for the fused step: ``env = [state bound, control cost, horizon,
    max_cycles, u_max, previous-action feature, time feature]`` float64 (the scalars in one array:
    numba's dispatch costs as much per scalar as per array), ``x0_mean (B, 1)``, the padded
    neighbour table and static mask ``table, mask (n, D)`` (read at each call: updated in place)."""

    env: Array
    x0_mean: Array
    table: Array
    mask: Array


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


def _edge_sums(w: int, lo: Any, hi: Any, ne1: Any, zslot: Any, zin: Array, be: Array, edges: EdgeList,
               unit_xi: bool) -> tuple[Any, Any]:
    """One agent's neighbour sums ``sum_e be[e] zin[2 col[e]]``, ``sum_e xi[e] zin[2 col[e] + 1]``
    over its edges ``lo..hi-1`` (``hi > lo``), in edge order. The first ``w`` slots take no branch
    on the degree: a slot past ``hi`` reads the zero at ``zslot`` (adds ``+-0``: the same value)
    with the coefficient of edge ``min(e, ne1)`` (finite); the edges past ``w`` run in a loop. A
    loop over a varying degree mispredicts its exit once per agent when the graph is too large
    for the branch predictor to learn its degrees; :func:`pad_width` picks ``w``. Called with a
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
    ``zin[n + k]``, where the edge list reads them (:func:`halo_columns`). A far neighbour's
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


def _rk4_rows(lo: int, hi: int, x: Array, r: Array, u: Array, t: Array, out: tuple[Array, Array],
              within: Array, step: RK4Constants, co: Coefficients, edges: EdgeList, scratch: Array) -> int:
    """RK4 step of rows ``lo..hi-1`` into ``out = (x_out, r_out)``, ``within[b] = |x_out[b]| <=
    bound`` (False for NaN too); returns the number of rows out of bound. ``scratch``
    (:func:`rk4_scratch`) holds the stage arrays."""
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


def _observation_row(b: int, x: Array, r: Array, table: Array, mask: Array, prev: Array, tf: float,
                     has_prev: bool, has_time: bool, out: Array) -> None:
    """Row ``b`` of :func:`observe` (``tf = t / horizon``)."""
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
                    ac: Array, rew: Array, rows: Array, flags: Array, ea: EnvArrays, obs: Array) -> bool:
    """The step counter, :func:`_post_row` and :func:`_observation_row` of row ``b``'s new state
    (``ea`` as :class:`EnvArrays`); returns whether the row's episode ended (``max_cycles``)."""
    env = ea.env
    has_prev, has_time = env[5] != 0.0, env[6] != 0.0
    count = steps[b] + 1
    steps[b] = count  # in place
    end = count >= env[3]
    flags[0, b] = ok
    flags[1, b] = False  # terminated: no row diverged (else the caller's guard recomputes)
    flags[2, b] = end
    horizon = env[2]
    _post_row(b, x_new, r_new, ac, ea.x0_mean, env[0], env[1], True, xc, rc, rew, rows, 1)
    tb = rows[0, b]
    tf = (tb if tb < horizon else horizon) / horizon if has_time else 0.0  # np.minimum(t, horizon) / horizon
    _observation_row(b, xc, rc, ea.table, ea.mask, ac, tf, has_prev, has_time, obs)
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
    u_max, bound = env[4], bound_arr[0]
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
    u_max = env[4]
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


_JIT_OPTIONS: dict[str, Any] = {"cache": True, "nogil": True, "error_model": "numpy"}
_BODIES = {"rk4_sparse": _rk4_sparse_body, "exact": _exact_body, "observation": _observation_body,
           "post_step": _post_step_body, "env_rk4_sparse": _env_rk4_body, "env_exact": _env_exact_body}
#: The helpers the bodies call, inlined by numba (``inline="always"``: each call site specialised).
_INLINE = ("_coeff_stages", "_edge_sums", "_agents", "_stage", "_row_metrics", "_finite_row", "_rk4_layout",
           "_rk4_constants",
           "_rk4_rows", "_exact_row", "_observation_row", "_post_row", "_by_row", "_count_non_finite",
           "_act_row", "_env_finish_row")
_serial: dict[str, Any] = {}  # name -> compiled serial body (the per-step lookups)
_parallel: dict[str, Any] = {}


def _jit(kernel: str, parallel: bool) -> Any:
    """The compiled (lazily, cached on disk) serial or ``prange``-parallel version of a body."""
    fn = (_parallel if parallel else _serial).get(kernel)
    if fn is None:
        import numba

        g = globals()
        if g["prange"] is range:
            g["prange"] = numba.prange
            for helper in _INLINE:
                g[helper] = numba.njit(inline="always", **_JIT_OPTIONS)(g[helper])
        fn = numba.njit(parallel=parallel, **_JIT_OPTIONS)(_BODIES[kernel])
        (_parallel if parallel else _serial)[kernel] = fn
    return fn


def num_threads() -> int:
    """Threads the parallel kernels use (numba's pool; 1 without numba)."""
    if not AVAILABLE:
        return 1
    import numba

    return int(numba.get_num_threads())


def _elementwise(kernel: str, size: int) -> Any:
    """The serial body below ``4 PARALLEL_MIN_WORK`` elements, else the parallel one."""
    fn = _serial.get(kernel) if size < 4 * PARALLEL_MIN_WORK else None
    return fn if fn is not None else _jit(kernel, size >= 4 * PARALLEL_MIN_WORK)


# ---------------------------------------------------------------------------- large-graph layout
#: A neighbour more than this many agents away from its agent is *far*: read through the halo
#: (:func:`halo_columns`). Nearer ones lie within a few cache lines of the agent's own values,
#: which the edge loop streams through anyway.
HALO_REACH = 64
#: No halo when more than this share of the edges is far (a random graph: copying nearly every
#: neighbour's value first costs more than it saves).
HALO_MAX_SHARE = 0.25
#: No halo below this many agents: while the stage arrays fit in the core's L2 cache (about 2 MiB
#: at this size) the far loads are cheap and the copy is pure cost.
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
#: this share with more neighbours than slots. A slot past an agent's degree costs about a
#: nanosecond, an agent with more neighbours than slots runs the loop whose exit mispredicts
#: (several nanoseconds).
PAD_MAX_OVERFLOW = 0.125
#: No padding below this many agents: the branch predictor learns the degrees of a small graph
#: (the same sequence at every stage), and the slots are pure cost.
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


# ---------------------------------------------------------------------------- the core's step
class CompiledStep:
    """One core's compiled step, its arguments bound once (the coefficient arrays are read at each
    call, so rows reset in place are seen): ``step(x, r, u, t) -> CoreStepOutput``. ``kernel``:
    ``"rk4_sparse"`` or ``"exact"``; ``args``: the kernel's arguments after the outputs (flat);
    ``scratch``: the RK4 stage arrays it writes (one call at a time), for a re-preparation of the
    same core to reuse."""

    __slots__ = ("_fn", "args", "kernel", "parallel", "scratch")

    def __init__(self, kernel: str, parallel: bool, args: tuple[Any, ...],
                 scratch: Array | None = None) -> None:
        self._fn: Any = None  # compiled on the first call (a core built and never stepped compiles nothing)
        self.kernel = kernel
        self.parallel = parallel
        self.args = args
        self.scratch = scratch

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> CoreStepOutput:
        # outputs allocated here: numba boxing returned arrays costs more than np.empty
        fn = self._fn
        if fn is None:
            fn = self._fn = _jit(self.kernel, self.parallel)
        x_out, r_out, t_out = np.empty_like(x), np.empty_like(r), np.empty_like(t)
        within = np.empty(t.shape, np.bool_)
        if self.parallel:
            import numba

            with numba.parallel_chunksize(1):  # dynamic scheduling: a busy core does not stall the step
                bad, oob = fn(x, r, u, t, x_out, r_out, t_out, within, *self.args)
        else:
            bad, oob = fn(x, r, u, t, x_out, r_out, t_out, within, *self.args)
        return CoreStepOutput(x_out, r_out, t_out, within, bad, oob)


def _prepare_rk4(core: Any, bbar: Array, scratch: Array | None, col: Array, pad: int) -> CompiledStep:
    """The compiled RK4 step of ``core`` with the nominal ``beta`` ``bbar (B, E)``."""
    c, graph, dtype = core.coeffs, core.graph, core.dtype
    batch, n, ne = core.batch_size, graph.n, graph.num_directed_edges
    h = core.dt / core.substeps
    consts = np.array([0.5 * h, h, h / 6.0, 2.0, 1.0, c.amplitude, core.divergence_bound, pad], dtype=dtype)
    parallel = batch > 1 and batch * (n + ne) * core.substeps >= PARALLEL_MIN_WORK
    chunk = max(1, -(-batch // (8 * num_threads()))) if parallel else batch
    xi_dir = np.array(core.xi_dir, dtype=dtype)
    scalars = np.array([core.dt, h, core.substeps, chunk, np.all(xi_dir == 1.0)], dtype=np.float64)
    co = Coefficients(c.alpha_bar, bbar, c.cos_phase_alpha, c.sin_phase_alpha, c.cos_phase_beta,
                      c.sin_phase_beta, c.weight, c.omega)
    # fresh writeable arrays: a read-only one (the graph's own arrays are) is another numba type,
    # so the same graph copied or unpickled (writeable again) would compile every kernel twice
    edges = EdgeList(np.array(graph.indptr, dtype=np.intp), col, xi_dir, np.array(core.xi_diag, dtype=dtype))
    work = rk4_scratch(-(-batch // chunk), n, col.shape[0], ne, c.omega.shape[1], dtype, scratch)
    return CompiledStep("rk4_sparse", parallel, (scalars, consts, *co, *edges, work), work)


def _prepare_exact(core: Any) -> CompiledStep:
    """The compiled zero-order-hold step of ``core`` (``core.zoh`` read at each call)."""
    n = core.graph.n
    parallel = core.batch_size > 1 and core.batch_size * n * n >= PARALLEL_MIN_WORK
    bound = np.array([core.divergence_bound], dtype=core.dtype)
    return CompiledStep("exact", parallel, (float(core.dt), core.zoh, core.reference_transition, bound))


class CoreStepper:
    """The core step of one :class:`~consensus_env.core.ConsensusCore` (:func:`bind_core`): its
    compiled step prepared once (``compiled``; RK4: its columns ``col`` (:func:`halo_columns`) and
    edge slots ``pad`` (:func:`pad_width`)); with lost links (``core.link_up``) prepared per call
    with ``beta`` masked (the scratch reused)."""

    def __init__(self, core: Any) -> None:
        self.core = core
        if core.method == "exact":
            self.compiled = _prepare_exact(core)
        else:
            graph = core.graph
            self.col = halo_columns(graph.n, graph.row, graph.col)  # far neighbours through its halo
            self.pad = pad_width(graph.indptr)  # its edge slots per agent
            self.compiled = _prepare_rk4(core, core.coeffs.beta_bar, None, self.col, self.pad)

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> CoreStepOutput:
        link = self.core.link_up
        if link is None:
            return self.compiled(x, r, np.ascontiguousarray(u, dtype=x.dtype), t)
        bbar = np.ascontiguousarray(self.core.coeffs.beta_bar * link, dtype=x.dtype)  # lost links: beta = 0
        fn = _prepare_rk4(self.core, bbar, self.compiled.scratch, self.col, self.pad)
        return fn(x, r, np.ascontiguousarray(u, dtype=x.dtype), t)


def bind_core(core: Any) -> CoreStepper:
    """The compiled step of ``core`` (RK4 on the edge list or the exact method)."""
    return CoreStepper(core)


# ---------------------------------------------------------------------------- the environment's step
class FusedEnvStep:
    """An engine's whole step in one compiled call (:func:`bind_env`):
    ``step(a, x, r, t, steps) -> StepOutput``.

    It does ``action = clip(a, -1, 1)``, the core step under ``u = u_max action``, ``steps += 1``
    (in place), then per row :func:`post_step` (local reward) and :func:`observe` of the new state,
    with the same operations (so the same values). If an action is NaN or +-inf it writes nothing
    (``steps`` included) and reports the number of such rows. ``a``: ``(B, n)`` real actions
    (C-contiguous, any real dtype: float32 actions are read as they are); with ``agent_rows`` any
    C-contiguous array of ``B n`` actions, rewards ``(B n,)`` and observations ``(B n, S)`` (one
    row per agent, the same memory order). Scratch (overwritten at each call, so nothing in it may
    be handed out): ``xc, rc`` the clipped new state, ``action`` the clipped actions.
    """

    def __init__(self, compiled: CompiledStep, arrays: EnvArrays, *, obs_size: int, obs_dtype: Any,
                 reward_dtype: Any, agent_rows: bool, batch: int, n: int, dtype: Any) -> None:
        work = np.zeros((3, batch, n), dtype)  # u, the clipped x, the clipped r
        self.xc, self.rc = work[1], work[2]
        self.action = np.zeros((batch, n))
        size = int(obs_size)
        shapes = ((batch * n,), (batch * n, size)) if agent_rows else ((batch, n), (batch, n, size))
        # what each call reads, in one attribute (an attribute load per field costs as much as a view)
        self._call = (_jit("env_" + compiled.kernel, compiled.parallel), compiled.parallel,
                      (work, self.action, *compiled.args, *arrays), (2, batch, n), np.dtype(dtype),
                      (4, batch), (3, batch), *shapes, np.dtype(reward_dtype), np.dtype(obs_dtype))

    def __call__(self, a: Array, x: Array, r: Array, t: Array, steps: Array) -> StepOutput:
        (fn, parallel, static, xr_shape, dtype, rows_shape, flags_shape, rew_shape, obs_shape, rew_dtype,
         obs_dtype) = self._call
        xr = np.empty(xr_shape, dtype)
        rows = np.empty(rows_shape)
        flags = np.empty(flags_shape, np.bool_)
        rew = np.empty(rew_shape, rew_dtype)
        obs = np.empty(obs_shape, obs_dtype)
        if parallel:
            import numba

            with numba.parallel_chunksize(1):  # dynamic scheduling, as CompiledStep
                bad, oob, ended = fn(a, x, r, t, steps, xr, rew, rows, flags, *static, obs)
        else:
            bad, oob, ended = fn(a, x, r, t, steps, xr, rew, rows, flags, *static, obs)
        return _new(StepOutput, (xr[0], xr[1], rows[0], flags[0], rew, rows, flags, obs, bad, oob, ended))


_new = tuple.__new__  # a NamedTuple without its Python-level __new__ (the fused step's hot path)


def mirrors(builder: LocalObservation) -> bool:
    """Whether the compiled observation (``_observation_row``) has ``builder``'s layout: the
    fields of :class:`LocalObservation`, then the optional previous action and time feature.
    A layout with other fields, or scale-free features, is built by ``builder.build`` (the
    reference) instead."""
    return bool(not builder.scale_free
                and builder.size == 3 + 3 * builder.max_degree + builder.prev_action + builder.time_feature)


def bind_env(engine: Any) -> FusedEnvStep | None:
    """The fused step of ``engine`` (:class:`FusedEnvStep`), or ``None`` where it does not apply:
    network conditions (they act between the core step and the observations), a reward other than
    ``"local"`` (the one the kernel mirrors), scale-free observations and actions (the kernel
    applies ``u = u_max a``), an observation layout the kernel does not mirror, or a core the
    numba backend does not step (the dense RK4 kernel)."""
    core = engine.core
    builder = engine.observation_builder
    if (engine.conditions is not None or engine.options.reward != "local" or engine.options.scale_free
            or not mirrors(builder) or not isinstance(core.stepper, CoreStepper)):
        return None
    arrays = EnvArrays(engine.env_constants, engine.x0_mean, builder.table, builder.mask)
    return FusedEnvStep(core.stepper.compiled, arrays, obs_size=builder.size, obs_dtype=builder.dtype,
                        reward_dtype=engine.reward_dtype, agent_rows=engine.agent_rows,
                        batch=core.batch_size, n=core.graph.n, dtype=core.dtype)


# ---------------------------------------------------------------------------- after a step
def post_step(x: Array, r: Array, a: Array | None, x0_mean: Array, bound: float, control_cost: float,
              local: bool) -> PostStep:
    """One pass over ``x, r (B, n)``: the state clipped to ``+-bound``, the local reward of the
    clipped state under actions ``a (B, n)`` (when ``local``) and its metrics (float64, sums in
    agent order); the values of the reference's :func:`consensus_env.backends.numpy.post_step`
    (clip and reward bit for bit, the sums to round-off)."""
    xc, rc, rew = np.empty_like(x), np.empty_like(r), np.empty(x.shape, np.float64)
    mets = np.empty((3, x.shape[0]))
    acts = rew if a is None else a  # (read only when local)
    _elementwise("post_step", x.size)(x, r, acts, x0_mean, float(bound), float(control_cost), bool(local),
                                      xc, rc, rew, mets)
    return PostStep(xc, rc, rew if local else None, StepMetrics(mets[0], mets[1], mets[2]))


def observe(builder: LocalObservation, x: Array, r: Array, t: Array | None, horizon: float,
            prev_action: Array | None, scale: Array | None = None) -> Array:
    """``builder.build(x, r, t=t, horizon=horizon, prev_action=prev_action)`` in one compiled pass
    (the same values) when the kernel mirrors the layout (:func:`mirrors`), else ``builder.build``
    (with ``scale``, the agents' scales of a scale-free builder)."""
    if not mirrors(builder):
        return reference.observe(builder, x, r, t, horizon, prev_action, scale)
    if x.ndim != 2 or x.shape[1] != builder.graph.n or r.shape != x.shape:
        return reference.observe(builder, x, r, t, horizon, prev_action)  # (which names the shapes)
    b = x.shape[0]
    out = np.empty((b, x.shape[1], builder.size), dtype=builder.dtype)
    prev = (np.zeros(x.shape) if prev_action is None else prev_action) if builder.prev_action else _NO_ROWS
    tt = (np.zeros(b) if t is None else t) if builder.time_feature else _NO_T
    _elementwise("observation", out.size)(x, r, builder.table, builder.mask, prev, tt, float(horizon),
                                          builder.prev_action, builder.time_feature, out)
    return out


_NO_ROWS = np.zeros((1, 1))
_NO_T = np.zeros(1)


# ---------------------------------------------------------------------------- the separate kernels
def clip_states(x: Array, r: Array, bound: float) -> tuple[Array, Array]:
    """The clipped state of :func:`post_step` alone (``clip(x, -bound, bound)``, the same for ``r``)."""
    out = post_step(x, r, None, np.zeros((x.shape[0], 1)), bound, 0.0, False)
    return out.xc, out.rc


def local_reward(x: Array, r: Array, a: Array, control_cost: float) -> Array:
    """The local reward of :func:`post_step` of an unclipped state (``-(x - r)^2 - c a^2``, float64)."""
    rew = post_step(x, r, a, np.zeros((x.shape[0], 1)), math.inf, control_cost, True).rewards
    assert rew is not None
    return rew


def consensus_metrics(x: Array, r: Array, x0_mean: Array) -> tuple[Array, Array, Array]:
    """The metrics of :func:`post_step` of an unclipped state: ``||x - mean(x)||``, ``||x - r||``,
    ``max_i |x_i - x0_mean|``, each ``(B,)`` float64."""
    return tuple(post_step(x, r, None, x0_mean, math.inf, 0.0, False).metrics)  # type: ignore[return-value]
