"""The one episode engine behind every environment and ``simulate``: ``B`` episodes over one core.

:class:`BatchedConsensusEnv` owns the core, the observation builder, the rewards, the
divergence flag and the time limit for ``B`` rows; it knows nothing of PettingZoo, Gymnasium or
SB3. The PettingZoo parallel env and the Gymnasium env are ``B = 1`` views of it, the vector env
and the SB3 adapter ``B``-row views, and :func:`consensus_env.simulate.simulate_batch` drives it
and records the trajectory. No shell copies any of this logic.

A step: the actions clipped to ``[-1, 1]`` and applied as ``u = u_max a`` (with ``scale_free``,
``u_i = min(action_gain s_i, u_max) a_i``), the core step (the
divergence guard included), the step counter, the clipped state, the network conditions, the
rewards, the metrics and the observations. The backend (:mod:`consensus_env.backends`, asked
once) runs all of it in one compiled call where it can (:meth:`step_observe`), else the engine
composes it from the backend's parts (:meth:`step`, then :meth:`observe`): the same values.

Randomness: row ``b`` draws its episodes from its own ``np.random.Generator`` (``rngs[b]``,
seeded with :func:`gymnasium.utils.seeding.np_random`), one :meth:`Scenario.sample` per reset,
so a row's episodes do not depend on the other rows or on ``B``.

Clipping: observations, the state, the rewards and the info metrics are computed from ``x, r``
clipped to ``+-state_bound``, ``state_bound = min(divergence_bound, 1e15)``
(:func:`~consensus_env.observations.clip_state`), so they stay finite (also in float32, also
squared) on the step where an episode diverges, when ``x`` may be far beyond the bound; until
then ``|x| <= divergence_bound`` and the clip changes nothing (unless ``divergence_bound`` itself
exceeds ``1e15``).

Network conditions (:mod:`consensus_env.conditions`): a scenario with a link model
(``link_model``, :mod:`consensus_env.links`) or imperfect information (``obs_noise_std``,
``own_noise_std``, ``delay_steps``, ``quantisation_step``, :mod:`consensus_env.channels`) -- these
are :class:`Scenario` fields, so any scenario override passes them -- adds, per row, a link
process driving the core's link state and a channel between the core and the observations. The
observation mask shows the lost links (their ``x_j``, ``r_j`` slots read 0) and the neighbour
values are the received ones. Their draws come from the row's generator after the scenario's
own draws at reset and once per step; a row whose episode has ended (a vector row waiting for
its autoreset) draws nothing, so row ``b`` still equals a single env seeded ``s + b``. Infos and
:meth:`metrics` then also hold ``link_connected_fraction`` and ``link_mean_lambda2`` (the
episode so far). Without any of them nothing changes: no draws, the same core method.

Copies: ``copy.deepcopy`` and ``pickle`` of an engine (and of every shell) give an engine that
continues bit for bit as the original: the backend's bound steps are dropped and bound again
for the copy's own arrays.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from consensus_env import limits, metrics
from consensus_env.backends import EnvConstants, EnvStep, PostStep, StepMetrics, StepOutput, get_backend
from consensus_env.checks import brief, check_seed
from consensus_env.conditions import NetworkConditions
from consensus_env.core import make_core
from consensus_env.envs.history import TrajectoryBuffer
from consensus_env.envs.options import (
    ENV_OPTIONS,
    EnvOptions,
    check_max_cycles,
    check_reset_options,
    float_dtype,
    resolve_scenario,
)
from consensus_env.envs.spaces import agent_action_space, build_spaces
from consensus_env.errors import EpisodeEndedError, InvalidActionError, InvalidParameterError, reject_unknown
from consensus_env.observations import LocalObservation, local_scale
from consensus_env.rewards import compute_reward
from consensus_env.scenarios import _OVERRIDES as SCENARIO_OVERRIDES
from consensus_env.scenarios import Scenario

STATE_CLIP = 1e15
AGENT_PREFIX = "agent_"

IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
#: :meth:`BatchedConsensusEnv.step_observe`: obs, rewards, terminated, truncated, done, any_done.
StepObserved = tuple[NDArray[Any], NDArray[np.floating[Any]], BoolArray, BoolArray, BoolArray, bool]


class _Unbound(enum.Enum):
    """The fused step before it is bound (an enum member: copies and pickles keep its identity)."""

    TOKEN = 0


_UNBOUND: Any = _Unbound.TOKEN


#: dtype kinds of real numbers: the actions accepted (bools, complex, strings and objects are not).
REAL_KINDS = frozenset("fiu")
#: The dtypes the compiled kernels take as they are; every other real dtype is read as float64.
KERNEL_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))


@dataclass(slots=True)
class RowState:
    """The engine's state of each environment row ``b`` (the arrays indexed by row).

    ``steps (B,)`` steps taken in the running episode; ``started (B,)`` reset at least once;
    ``rngs`` one generator per row (``None`` until seeded or first used); the episode's initial
    state ``x0 (B, n)``, its mean ``x0_mean (B, 1)`` and spread ``s0 (B,)``
    (:func:`~consensus_env.metrics.initial_spread`, the ``log_error`` reward's scale); the agents'
    scales ``obs_scale (B, n)`` (:func:`~consensus_env.observations.local_scale` of ``x0``) and
    input gains ``u_gain (B, n)`` (``u_max``, or ``min(action_gain s_i, u_max)`` with
    ``scale_free``); the clipped previous actions ``prev_action (B, n)`` and clipped state ``xc,
    rc (B, n)`` (possibly the fused step's scratch, which its next call rewrites)."""

    steps: NDArray[np.int64]
    started: BoolArray
    rngs: list[np.random.Generator | None]
    x0: NDArray[np.float64]
    x0_mean: NDArray[np.float64]
    s0: NDArray[np.float64]
    obs_scale: NDArray[np.float64]
    u_gain: NDArray[np.float64]
    prev_action: NDArray[np.float64]
    xc: NDArray[Any]
    rc: NDArray[Any]

    @classmethod
    def initial(cls, batch: int, n: int, u_max: float) -> RowState:
        """``batch`` rows of ``n`` agents before any reset."""
        return cls(steps=np.zeros(batch, dtype=np.int64), started=np.zeros(batch, dtype=bool),
                   rngs=[None] * batch, x0=np.zeros((batch, n)), x0_mean=np.zeros((batch, 1)),
                   s0=np.ones(batch), obs_scale=np.ones((batch, n)), u_gain=np.full((batch, n), u_max),
                   prev_action=np.zeros((batch, n)), xc=np.zeros((batch, n)), rc=np.zeros((batch, n)))


def real_array(action: Any, what: str) -> NDArray[Any]:
    """``action`` as a float64 or float32 array, or :class:`InvalidActionError` naming ``what``.

    The one entry point of actions into the engine: only real numbers (int or float scalars and
    arrays of any size: ``int8`` .. ``uint64``, ``float16`` .. ``longdouble``) are actions. float32
    and float64 come back as they are; every other real dtype as its values in float64 (so every
    backend steps them alike: the compiled kernels see float32 or float64 only). Bools, complex
    numbers, strings, datetimes and other objects (``None`` included) are rejected, not coerced,
    and so is a tensor numpy cannot read (one that requires grad, on a GPU, or of a dtype numpy
    lacks); the message is one line."""
    if type(action) is np.ndarray and action.dtype in KERNEL_DTYPES:  # the common case, without asarray
        return action
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError, RuntimeError) as exc:  # ragged sequences; torch: requires grad, cuda
        if "Tensor" in type(action).__name__ or "Tensor" in str(exc):
            raise InvalidActionError(f"{what}: must be real numbers; got a tensor numpy cannot read "
                                     f"({brief(str(exc))}); pass tensor.detach().cpu()") from None
        raw = None
    if raw is None or raw.dtype.kind not in REAL_KINDS:
        shown = brief(action)
        dtype = "" if raw is None or raw.dtype == object or "dtype" in shown else f" (dtype {raw.dtype})"
        raise InvalidActionError(f"{what}: must be real numbers (int or float), got {shown}{dtype}")
    if raw.dtype in KERNEL_DTYPES:
        return raw
    with np.errstate(over="ignore"):  # (a longdouble beyond float64 becomes inf: refused as not finite)
        return raw.astype(np.float64)


class BatchedConsensusEnv:
    """``B`` independent consensus episodes stepped together.

    Args:
        scenario: a registered scenario name or a :class:`Scenario`.
        batch_size: ``B``.
        dt: step length in seconds.
        max_cycles: steps per episode before truncation.
        where: the caller's name, used in error messages.
        reward_dtype: dtype of the rewards :meth:`step_observe` returns, ``np.float64`` or
            ``np.float32`` (SB3's; computed in float64 and rounded).
        agent_rows: :meth:`step_observe` returns one row per agent, observations ``(B n, S)`` and
            rewards ``(B n,)``, and takes the actions as any array of ``B n`` values (the SB3
            adapter's layout: the same memory, no reshape per step).
        **options: environment options (:data:`~consensus_env.envs.options.ENV_OPTIONS`) and
            scenario overrides (any keyword of :func:`make_scenario`).

    Attributes (public, read by controllers): ``scenario``, ``dt``, ``max_cycles``, ``u_max``,
    ``observation_builder``, ``core``; plus ``n`` (agents), ``agents`` (names), ``steps (B,)``,
    ``x0 (B, n)``, ``x0_mean (B, 1)``, ``prev_action (B, n)`` (the clipped previous actions, a
    fresh copy per read), ``rngs`` (one generator per row), ``obs_size`` and ``obs_slices`` (name
    -> slice of one agent's observation: the :class:`LocalObservation` fields, then with
    ``graph_obs`` ``nbr_index``, ``edge_weight``, ``agent_index``), the cached spaces
    ``agent_observation_space``, ``agent_action_space``, ``state_space``, ``history`` (only
    once rendering is enabled), and ``obs_scale (B, n)`` (the agents' scales ``s_i``,
    :func:`~consensus_env.observations.local_scale` of the episode's ``x0``, which ``scale_free``
    observations and actions use); the per-row ones are views of ``row_state`` (:class:`RowState`,
    the engine's per-row state in one record), and ``env_constants``
    (:class:`~consensus_env.backends.EnvConstants`) holds the scalars of the fused step.
    """

    def __init__(self, scenario: Scenario | str = "paper-a", *, batch_size: int = 1, dt: float = 0.01,
                 max_cycles: int = 1000, where: str = "BatchedConsensusEnv", reward_dtype: Any = np.float64,
                 agent_rows: bool = False, **options: Any) -> None:
        reject_unknown(options, (*ENV_OPTIONS, *SCENARIO_OVERRIDES), where)
        self._where = where
        dtype = float_dtype(reward_dtype)
        if dtype is None:
            raise InvalidParameterError(f"reward_dtype: must be np.float64 or np.float32, "
                                        f"got {brief(reward_dtype)}")
        self.reward_dtype = dtype
        if not isinstance(agent_rows, (bool, np.bool_)):
            raise InvalidParameterError(f"agent_rows: must be True or False, got {brief(agent_rows)}")
        self.agent_rows = bool(agent_rows)
        env_kwargs = {k: options.pop(k) for k in list(options) if k in ENV_OPTIONS}
        self.options = opts = EnvOptions.from_kwargs(env_kwargs)
        self.scenario = sc = resolve_scenario(scenario, options)
        if isinstance(batch_size, (int, np.integer)) and not isinstance(batch_size, bool) and batch_size >= 1:
            graph_fields = 2 * sc.graph.max_degree + 1 if opts.graph_obs else 0
            extra = int(opts.prev_action) + int(opts.time_feature) + graph_fields  # (beyond 3 + 3 D)
            limits.check_scenario(sc, batch_size=int(batch_size), method=opts.method, obs_extra=extra)
        self.core = make_core(sc, batch_size, dt, opts.method, substeps=opts.substeps, backend=opts.backend,
                              device=opts.device)
        self._backend = get_backend(self.core.backend)
        self.batch_size = self.core.batch_size
        self.dt = self.core.dt
        self._max_cycles = check_max_cycles(max_cycles, self.dt)
        self.u_max = float(sc.u_max)
        self.n = n = sc.n_agents
        self.agents: tuple[str, ...] = tuple(f"{AGENT_PREFIX}{i}" for i in range(n))
        self.observation_builder = LocalObservation(sc.graph, prev_action=opts.prev_action,
                                                    time_feature=opts.time_feature, dtype=opts.obs_dtype,
                                                    scale_free=opts.scale_free, slots=opts.max_degree)
        if opts.graph_obs and self.observation_builder.unpadded is not None:
            raise InvalidParameterError("max_degree: padded neighbour slots and graph_obs cannot be combined")
        self.state_bound = min(float(sc.divergence_bound), STATE_CLIP)
        self.conditions: NetworkConditions | None = None  # link failures, imperfect information
        if NetworkConditions.active(sc):
            self.conditions = NetworkConditions(sc, self.core, bound=self.state_bound)
        spaces = build_spaces(sc, self.observation_builder, graph_obs=opts.graph_obs, bound=self.state_bound)
        self.obs_slices, self.obs_size = spaces.obs_slices, spaces.obs_size
        self._graph_block = spaces.graph_block
        self.obs_low, self.obs_high = spaces.obs_low, spaces.obs_high
        self.agent_observation_space = spaces.agent_observation_space
        self.agent_action_space = spaces.agent_action_space
        self.state_space = spaces.state_space
        b = self.batch_size
        self.row_state = rs = RowState.initial(b, n, self.u_max)
        self._all_started = False  # row_state.started.all()
        self.history: TrajectoryBuffer | None = None
        self._renderer: Any = None
        # the last reset's or step's output, which holds the metrics of the clipped state
        self._last: PostStep | StepOutput = PostStep(rs.xc, rs.rc, None,
                                                     StepMetrics(np.zeros(b), np.zeros(b), np.zeros(b)))
        #: the scalars of the backend's fused step (bound again when they change)
        self.env_constants = EnvConstants(self.state_bound, opts.control_cost, self.horizon, self._max_cycles,
                                          self.u_max, opts.prev_action, opts.time_feature)
        self._fused: EnvStep | None = _UNBOUND  # the backend's fused step, bound on first use
        self._substeps = np.full(b, self.core.substeps)  # (the metrics' substeps, copied per call)

    # ------------------------------------------------------------------ copy and pickle
    def __getstate__(self) -> dict[str, Any]:
        """The engine's state without its fused step (bound to this engine's arrays) and the
        renderer: a copy or an unpickled engine binds its own on first use and continues bit for
        bit as this one. The clipped state and the previous actions, which may be the fused
        step's scratch, are copied out of it."""
        state = self.__dict__.copy()
        rs = self.row_state
        state["row_state"] = replace(rs, xc=rs.xc.copy(), rc=rs.rc.copy(), prev_action=rs.prev_action.copy())
        state["_fused"] = _UNBOUND
        state["_renderer"] = None
        del state["_backend"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._backend = get_backend(self.core.backend)

    # ------------------------------------------------------------------ spaces
    def new_agent_action_space(self) -> Any:
        """A fresh ``Box(-1, 1, (1,), float32)`` (one object per agent, each seeded separately)."""
        return agent_action_space()

    # ------------------------------------------------------------------ properties
    @property
    def max_cycles(self) -> int:
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._max_cycles = check_max_cycles(value, self.dt)
        self.env_constants = self.env_constants._replace(horizon=self.horizon, max_cycles=self._max_cycles)
        self._fused = _UNBOUND  # (bound with the constants)

    @property
    def horizon(self) -> float:
        """Episode length ``max_cycles * dt`` in seconds (the time feature is ``t / horizon``)."""
        return self._max_cycles * self.dt

    @property
    def prev_action(self) -> NDArray[np.float64]:
        """The clipped actions of the last step ``(B, n)`` (0 after a reset): a fresh copy."""
        return self.row_state.prev_action.copy()

    @property
    def steps(self) -> NDArray[np.int64]:
        """Steps taken in each row's running episode ``(B,)`` (the engine's array: read it)."""
        return self.row_state.steps

    @property
    def x0(self) -> NDArray[np.float64]:
        """Each row's initial state ``(B, n)`` (the engine's array: read it)."""
        return self.row_state.x0

    @property
    def x0_mean(self) -> NDArray[np.float64]:
        """The mean of each row's initial state ``(B, 1)`` (the engine's array: read it)."""
        return self.row_state.x0_mean

    @property
    def obs_scale(self) -> NDArray[np.float64]:
        """The agents' scales ``s_i`` of each row's episode ``(B, n)`` (the engine's array: read it)."""
        return self.row_state.obs_scale

    @property
    def rngs(self) -> list[np.random.Generator | None]:
        """One generator per row (``None`` until seeded or first used): the engine's list."""
        return self.row_state.rngs

    @property
    def input_gain(self) -> NDArray[np.float64]:
        """``g (B, n)`` of the action mapping ``u = g a``: ``u_max``, or with ``scale_free``
        ``min(action_gain s_i, u_max)`` (the episode's); a fresh array."""
        return self.row_state.u_gain.copy()

    def applied_input(self) -> NDArray[np.float64]:
        """The physical input ``u (B, n)`` the last step held, ``input_gain * a`` (0 after a reset);
        a fresh array."""
        rs = self.row_state
        return rs.prev_action * rs.u_gain

    # ------------------------------------------------------------------ seeding and reset
    def seed_rows(self, rows: IntArray | range, seeds: list[int | None]) -> None:
        """Give row ``rows[k]`` a fresh generator seeded ``seeds[k]``; ``None`` keeps the current one."""
        for b, seed in zip(rows, seeds, strict=True):
            seed = check_seed(seed)
            if seed is not None:
                self.row_state.rngs[b] = seeding.np_random(seed)[0]

    def rng(self, b: int) -> np.random.Generator:
        """Row ``b``'s generator (created from fresh entropy on first use)."""
        rngs = self.row_state.rngs
        g = rngs[b]
        if g is None:
            g = rngs[b] = seeding.np_random(None)[0]
        return g

    def reset_options(self, options: Any, strict: bool = True) -> dict[str, Any]:
        """The shells' ``reset(options=...)``, validated (:func:`~.options.check_reset_options`)."""
        return check_reset_options(options, self._where, strict)

    def reset_rows(self, rows: IntArray) -> None:
        """Start new episodes in ``rows (k,)``, each drawn from its row's own generator."""
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        draws = [self.scenario.sample(self.rng(int(b))) for b in rows]
        x0 = np.stack([d[0] for d in draws])
        self.core.reset_rows(rows, x0, [d[1] for d in draws])
        rs = self.row_state
        if not self._all_started:
            rs.started[rows] = True
            self._all_started = bool(rs.started.all())
        rs.steps[rows] = 0
        rs.x0[rows] = x0
        rs.x0_mean[rows] = np.add.reduce(x0, axis=1, keepdims=True) / self.n
        if self.options.reward == "log_error":
            rs.s0[rows] = metrics.initial_spread(x0)
        rs.obs_scale[rows] = local_scale(self.scenario.graph, x0)
        if self.options.scale_free:
            rs.u_gain[rows] = np.minimum(self.options.action_gain * rs.obs_scale[rows], self.u_max)
        rs.prev_action[rows] = 0.0
        core = self.core
        post = self._backend.post_step(core.x, core.r, None, rs.x0_mean, self.state_bound, 0.0, False)
        rs.xc, rs.rc, self._last = post.xc, post.rc, post
        if self.conditions is not None:
            self.conditions.reset_rows(rows, [self.rng(int(b)) for b in rows], rs.xc[rows], rs.rc[rows])
        if self.history is not None:
            self.history.restart(rows, self.core.t[rows], rs.xc[rows], rs.rc[rows])

    # ------------------------------------------------------------------ step
    def step(self, actions: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Advance all rows one step under normalised actions ``(B, n)`` (already validated finite).

        Actions (any real dtype, taken as float64) are clipped to ``[-1, 1]`` and applied as
        ``u = u_max a`` (with ``scale_free``: ``u_i = min(action_gain s_i, u_max) a_i``). Returns
        rewards ``(B, n)`` float64, ``terminated (B,)`` (diverged) and ``truncated (B,)``
        (``max_cycles`` reached). The composed step: the core's step, then
        :meth:`_after_core_step` (what :meth:`step_observe` fuses where the backend can)."""
        self._check_started()
        a = np.minimum(np.maximum(np.asarray(actions, dtype=np.float64), -1.0), 1.0)
        cond, rs = self.conditions, self.row_state
        live = None if cond is None else np.flatnonzero((rs.steps < self._max_cycles) & ~self.core.diverged)
        self.core.step(a * rs.u_gain if self.options.scale_free else a * self.u_max)
        rs.steps += 1
        rs.prev_action = a
        return self._after_core_step(a, live)

    def step_observe(self, actions: NDArray[Any]) -> StepObserved:
        """:meth:`step` then :meth:`observe` of all rows: ``(obs, rewards, terminated, truncated,
        done, any_done)`` with rewards ``(B, n)`` in the env's ``reward_dtype``, ``done =
        terminated | truncated (B,)`` (possibly the same array as ``truncated``: read it, do not
        write it) and ``any_done = done.any()``; all fresh arrays (with ``agent_rows``, obs
        ``(B n, S)`` and rewards ``(B n,)``).

        One call of the backend's fused step (:func:`consensus_env.backends.numba.bind_env`: the
        actions, the core step, the step counter, the post-step pass and the observations) where
        it has one for this engine (numba backend, no network conditions, local reward, plain
        observations and actions); else the
        two calls. The same values either way (tested). A non-finite action raises
        :class:`InvalidActionError` naming its environment row and agent, before any state changes
        (the environments leave this check to it).
        """
        fused = self._fused
        if fused is _UNBOUND:
            fused = self._fused = self._backend.bind_env(self)
        if fused is None:
            a = self._by_row(actions)
            self.check_finite(a)
            return self._observed(*self.step(a))
        if not self._all_started:
            self._check_started()
        core, rs = self.core, self.row_state
        out = fused(np.ascontiguousarray(actions), core.x, core.r, core.t, rs.steps)  # steps += 1, in place
        _, _, _, _, rewards, _, flags, obs, n_bad, n_out, n_ended = out
        if n_bad:  # (the fused step wrote nothing)
            self.check_finite(self._by_row(actions))  # names the environment row and agent
            raise InvalidActionError("u: inputs must be finite, got NaN or inf")
        a = rs.prev_action = fused.action  # (the fused step's scratch: rewritten by its next call)
        if n_out or core.any_diverged:  # the guard changes rows: everything from the guarded state
            core.commit(out)
            return self._observed(*self._after_core_step(a, None))
        core.commit(out)
        rs.xc, rs.rc = fused.xc, fused.rc
        self._last = out  # (its metrics are read when asked for)
        if self.history is not None:
            self.history.push(core.t, rs.xc, rs.rc)
        if self._graph_block is not None:
            obs = self._with_graph_block(obs)
        truncated = flags[2]  # no row terminated, so done is truncated (the same array)
        return obs, rewards, flags[1], truncated, truncated, n_ended > 0

    def _by_row(self, actions: NDArray[Any]) -> NDArray[Any]:
        """The actions of :meth:`step_observe` as ``(B, n)``."""
        a = np.asarray(actions)
        return a.reshape(self.batch_size, self.n) if self.agent_rows else a

    def _observed(self, rewards: NDArray[np.float64], terminated: NDArray[np.bool_],
                  truncated: NDArray[np.bool_]) -> StepObserved:
        done = terminated | truncated
        obs, rew = self.observe(), rewards.astype(self.reward_dtype, copy=False)
        if self.agent_rows:
            obs, rew = obs.reshape(self.batch_size * self.n, -1), rew.reshape(-1)
        return obs, rew, terminated, truncated, done, bool(done.any())

    def _check_started(self) -> None:
        if not self._all_started:
            never = np.flatnonzero(~self.row_state.started).tolist()
            raise EpisodeEndedError(f"step: no episode is running (environment rows {never} were never "
                                    "reset); call reset()")

    def _after_core_step(self, a: NDArray[np.float64], live: IntArray | None
                         ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Everything after the core step of :meth:`step`: the backend's post-step pass (clip,
        local reward, metrics), the network conditions, the history and the rewards (``"log_error"``:
        an episode that ends by divergence counts its term for the steps it has left)."""
        o, core, rs = self.options, self.core, self.row_state
        local = o.reward == "local"
        post = self._backend.post_step(core.x, core.r, a, rs.x0_mean, self.state_bound, o.control_cost, local)
        rs.xc, rs.rc, self._last = post.xc, post.rc, post
        if self.conditions is not None and live is not None:  # ended rows (awaiting reset) draw nothing
            self.conditions.after_step(live, [self.rng(int(b)) for b in live], rs.xc, rs.rc)
        if self.history is not None:
            self.history.push(core.t, rs.xc, rs.rc)
        terminated = core.diverged.copy()
        if post.rewards is not None:
            rewards = post.rewards
        elif o.reward == "log_error":
            remaining = np.where(terminated, np.maximum(self._max_cycles - rs.steps, 0), 0)
            rewards = compute_reward(o.reward, rs.xc, rs.rc, a, o.control_cost, x0_mean=rs.x0_mean, s0=rs.s0,
                                     remaining=remaining)
        else:
            rewards = compute_reward(o.reward, rs.xc, rs.rc, a, o.control_cost)
        return rewards, terminated, rs.steps >= self._max_cycles

    # ------------------------------------------------------------------ views
    def observe(self, rows: IntArray | None = None) -> NDArray[Any]:
        """Local observations ``(k, n, obs_size)`` of ``rows`` (all rows if ``None``), fresh.

        Scale-free observations under network conditions: the channel writes the received values
        into the plain observations, which are then rescaled (relative to the measured own state)."""
        return self._observe(rows, plain=False)

    def observe_plain(self, rows: IntArray | None = None) -> NDArray[np.float64]:
        """The plain float64 values the observations are built from (for scale-free observations:
        before the rescaling), in the layout of ``observation_builder.plain``, fresh: what a
        classical controller acting beside a learner reads (the same received values)."""
        return self._observe(rows, plain=True)

    def _observe(self, rows: IntArray | None, plain: bool) -> NDArray[Any]:
        rs = self.row_state
        x, r, t, u = rs.xc, rs.rc, self.core.t, rs.prev_action
        if rows is not None:
            x, r, t, u = x[rows], r[rows], t[rows], u[rows]
        h = self.horizon
        t, prev = np.minimum(t, h), (u if self.options.prev_action else None)
        builder = self.observation_builder.plain if plain else self.observation_builder
        scale = None if not builder.scale_free else rs.obs_scale if rows is None else rs.obs_scale[rows]
        if self.conditions is None:
            obs = self._backend.observe(builder, x, r, t, h, prev, scale)
        else:  # (the channel writes the graph's own neighbour slots; padding, if any, comes after)
            inner = builder.unpadded or builder
            which = slice(None) if rows is None else rows
            obs = self.conditions.observe(inner.plain, x, r, which, t=t, horizon=h, prev_action=prev)
            if scale is not None:
                obs = inner.rescale(obs, scale)
            if inner is not builder:
                obs = builder.pad(obs)
        return obs if plain else self._with_graph_block(obs)

    def _with_graph_block(self, obs: NDArray[Any]) -> NDArray[Any]:
        if self._graph_block is None:
            return obs
        if obs.ndim == 2:  # (agent_rows: B n rows)
            return np.concatenate([obs, np.tile(self._graph_block, (obs.shape[0] // self.n, 1))], axis=1)
        block = np.broadcast_to(self._graph_block, (obs.shape[0], *self._graph_block.shape))
        return np.concatenate([obs, block], axis=2)

    def state(self, b: int = 0) -> NDArray[Any]:
        """Global state of row ``b``: ``(2n,)`` = ``[x, r]`` (clipped), in the observation dtype."""
        return np.concatenate([self.row_state.xc[b], self.row_state.rc[b]]).astype(self.options.obs_dtype)

    def states(self) -> NDArray[Any]:
        """Global states of every row: ``(B, 2n)``, row ``b`` equal to :meth:`state` ``(b)``, fresh."""
        rs = self.row_state
        return np.concatenate([rs.xc, rs.rc], axis=1).astype(self.options.obs_dtype, copy=False)

    def metrics(self, rows: IntArray | slice = slice(None)) -> dict[str, NDArray[Any]]:
        """Consensus metrics of ``rows``, arrays ``(k,)``: ``t`` (s), ``disagreement``
        ``||x - mean(x)||``, ``tracking_error`` ``||x - r||``, ``final_error``
        ``max_i |x_i - mean(x(0))|`` (the paper's final error, so far), ``diverged``, of the
        clipped state, computed by the backend with the step (:mod:`consensus_env.metrics`); and
        ``substeps``, the RK4 substeps per step (``substeps="auto"``'s choice; 1 for the exact method)."""
        m = self._last.metrics
        out = {
            "t": self.core.t[rows].copy(),
            "disagreement": m.disagreement[rows].copy(),
            "tracking_error": m.tracking_error[rows].copy(),
            "final_error": m.final_error[rows].copy(),
            "diverged": self.core.diverged[rows].copy(),
            "substeps": self._substeps[rows].copy(),
        }
        if self.conditions is not None:
            out.update(self.conditions.stats(rows))
        return out

    def info(self, b: int = 0) -> dict[str, Any]:
        """Row ``b``'s :meth:`metrics` as Python scalars (single-env infos): the same values."""
        m = self._last.metrics
        return {
            "t": float(self.core.t[b]),
            "disagreement": float(m.disagreement[b]),
            "tracking_error": float(m.tracking_error[b]),
            "final_error": float(m.final_error[b]),
            "diverged": bool(self.core.diverged[b]),
            "substeps": self.core.substeps,
            **({} if self.conditions is None
               else {k: float(v[0]) for k, v in self.conditions.stats(np.array([b])).items()}),
        }

    # ------------------------------------------------------------------ validation helpers
    def check_finite(self, a: NDArray[Any], mask: NDArray[np.bool_] | None = None) -> None:
        """Raise :class:`InvalidActionError` naming the environment row and agent of the first
        non-finite entry of ``a (B, n)`` (only where ``mask (B,)`` is True, if given)."""
        ok = np.isfinite(a)
        if ok.all():
            return
        bad = ~ok if mask is None else ~ok & mask[:, None]
        if bad.any():
            b, i = (int(v) for v in np.argwhere(bad)[0])
            where = f"environment {b}, " if self.batch_size > 1 else ""
            raise InvalidActionError(f"action for {where}{self.agents[i]} is {a[b, i]!r}; "
                                     "actions must be finite numbers in [-1, 1]")

    def to_float_array(self, action: Any, what: str) -> NDArray[np.float64]:
        """``action`` as a float64 array, or :class:`InvalidActionError` naming ``what`` (see
        :func:`real_array`)."""
        return real_array(action, what).astype(np.float64, copy=False)

    def real_array(self, action: Any, what: str) -> NDArray[Any]:
        """:func:`real_array` (``action`` as a float64 or float32 array, or InvalidActionError)."""
        return real_array(action, what)

    # ------------------------------------------------------------------ rendering
    def enable_history(self) -> TrajectoryBuffer:
        """Start recording the recent states of every row (needed for rendering)."""
        if self.history is None:
            self.history = TrajectoryBuffer(self.batch_size, self.n)
            rs = self.row_state
            self.history.restart(np.arange(self.batch_size), self.core.t, rs.xc, rs.rc)
        return self.history

    def render(self, b: int, mode: str) -> NDArray[np.uint8] | None:
        """Draw row ``b``: an RGB frame for ``mode="rgb_array"``, a window for ``"human"``."""
        from consensus_env.envs.render import ConsensusRenderer  # (matplotlib: imported when rendering)

        history = self.enable_history()
        if self._renderer is None or self._renderer.mode != mode:
            self.close()
            self._renderer = ConsensusRenderer(self.scenario.graph, mode=mode, title=self.scenario.name)
        t, x, r = history.row(b)
        target = float(self.row_state.x0[b].mean())
        frame: NDArray[np.uint8] | None = self._renderer.draw(t, x, r, target=target)
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
