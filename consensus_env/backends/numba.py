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

The kernels are in :mod:`consensus_env.backends.compiled` (imported, and numba with it, when a
compiled step is first prepared; compiled on first use, seconds per specialisation, and cached
on disk); this module prepares their arguments and calls them. At ``B = 1`` a numpy step is
dozens of small array operations, so the compiled step wins by its lower call overhead; at
large ``B`` the fused RK4 reads each row's state and coefficients once per step instead of once
per array operation. The kernels write only into the fresh output arrays they are
given (the fused step also into its own scratch and the step counter, in place), and report
whether the input (``u``, or the actions) was finite, so the caller can raise before committing
any state (the fused step checks the actions before it writes anything).
"""

from __future__ import annotations

import importlib.util
import os
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.backends import numpy as reference
from consensus_env.backends.base import CoreStepOutput, EnvConstants, PostStep, StepMetrics, StepOutput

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


# ---------------------------------------------------------------------------- the kernels
_kernels: dict[tuple[str, bool], Any] = {}  # (name, parallel) -> compiled body


def _jit(kernel: str, parallel: bool) -> Any:
    """The serial or ``prange``-parallel body ``kernel`` of :mod:`consensus_env.backends.compiled`
    (which imports numba: on first use), compiled once per process (cached on disk)."""
    fn = _kernels.get((kernel, parallel))
    if fn is None:
        from consensus_env.backends import compiled

        fn = _kernels[kernel, parallel] = compiled.compile_kernel(kernel, parallel)
    return fn


def _elementwise(kernel: str, size: int) -> Any:
    """The serial body below ``4 PARALLEL_MIN_WORK`` elements, else the parallel one."""
    return _jit(kernel, size >= 4 * PARALLEL_MIN_WORK)


def num_threads() -> int:
    """Threads the parallel kernels use (numba's pool; 1 without numba)."""
    if not AVAILABLE:
        return 1
    import numba

    return int(numba.get_num_threads())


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


def rk4_scratch(chunks: int, n: int, ncol: int, ne: int, modes: int, dtype: Any,
                out: Array | None = None) -> Array:
    """The RK4 kernel's scratch ``(chunks, L)`` (one row per chunk of environment rows run in
    parallel): three stage arrays ``(2 (n + F + 1),)`` (``F = ncol - ne`` the halo, then a zero), the
    running sum ``(2 n,)``, the stage coefficients ``(3, n)``, ``(3, ne)``, ``(3, 2 modes)``, a gap
    apart (:func:`consensus_env.backends.compiled.rk4_layout`); ``out`` when it has that shape and
    dtype."""
    from consensus_env.backends import compiled

    size = compiled.rk4_layout(n, ncol, ne, modes)[-1]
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
    # the kernel's argument groups, flat (consensus_env.backends.compiled.Coefficients, EdgeList)
    co = (c.alpha_bar, bbar, c.cos_phase_alpha, c.sin_phase_alpha, c.cos_phase_beta, c.sin_phase_beta,
          c.weight, c.omega)
    # fresh writeable arrays: a read-only one (the graph's own arrays are) is another numba type,
    # so the same graph copied or unpickled (writeable again) would compile every kernel twice
    edges = (np.array(graph.indptr, dtype=np.intp), col, xi_dir, np.array(core.xi_diag, dtype=dtype))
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

    def __init__(self, compiled: CompiledStep, arrays: tuple[Array, ...], *, obs_size: int, obs_dtype: Any,
                 reward_dtype: Any, agent_rows: bool, batch: int, n: int, dtype: Any) -> None:
        work = np.zeros((3, batch, n), dtype)  # u, the clipped x, the clipped r
        self.xc, self.rc = work[1], work[2]
        self.action = np.zeros((batch, n))
        size = int(obs_size)
        shapes = ((batch * n,), (batch * n, size)) if agent_rows else ((batch, n), (batch, n, size))
        # what each call reads, in one attribute (an attribute load per field costs as much as a view)
        self._call: tuple[Any, ...] = (_jit("env_" + compiled.kernel, compiled.parallel), compiled.parallel,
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
    constants: EnvConstants = engine.env_constants
    # consensus_env.backends.compiled.EnvArrays, flat; the constants as one array in field order
    arrays = (np.array(constants, dtype=np.float64), engine.x0_mean, builder.table, builder.mask)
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

