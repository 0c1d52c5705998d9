"""The one engine behind every environment shell: ``B`` episodes over one :class:`ConsensusCore`.

:class:`BatchedConsensusEnv` owns the core, the observation builder, the rewards, the
divergence flag and the time limit for ``B`` rows; it knows nothing of PettingZoo, Gymnasium or
SB3. The PettingZoo parallel env and the Gymnasium env are ``B = 1`` views of it, the vector env
and the SB3 adapter ``B``-row views. No shell copies any of this logic.

Randomness: row ``b`` draws its episodes from its own ``np.random.Generator`` (``rngs[b]``,
seeded with :func:`gymnasium.utils.seeding.np_random`), one :meth:`Scenario.sample` per reset,
so a row's episodes do not depend on the other rows or on ``B``.

Clipping: observations, the state, the rewards and the info metrics are computed from ``x, r``
clipped to ``+-state_bound``, ``state_bound = min(divergence_bound, 1e15)``, so they stay
finite (also in float32, also squared) on the step where an episode diverges, when ``x`` may
be far beyond the bound; until then ``|x| <= divergence_bound`` and the clip changes nothing
(unless ``divergence_bound`` itself exceeds ``1e15``).

Network conditions (:mod:`consensus_env.conditions`): a scenario with a link model
(``link_model``, :mod:`consensus_env.links`) or imperfect information (``obs_noise_std``,
``own_noise_std``, ``delay_steps``, ``quantisation_step``, :mod:`consensus_env.channels`) — these
are :class:`Scenario` fields, so any scenario override passes them — adds, per row, a link
process driving the core's link state and a channel between the core and the observations. The
observation mask shows the lost links (their ``x_j``, ``r_j`` slots read 0) and the neighbour
values are the received ones. Their draws come from the row's generator after the scenario's
own draws at reset and once per step; a row whose episode has ended (a vector row waiting for
its autoreset) draws nothing, so row ``b`` still equals a single env seeded ``s + b``. Infos and
:meth:`metrics` then also hold ``link_connected_fraction`` and ``link_mean_lambda2`` (the
episode so far). Without any of them nothing changes: no draws, the same core method.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from numpy.typing import NDArray

from consensus_env import kernels
from consensus_env.conditions import NetworkConditions
from consensus_env.core import METHODS, ConsensusCore, make_core
from consensus_env.errors import EpisodeEndedError, InvalidActionError, InvalidParameterError, reject_unknown
from consensus_env.observations import LocalObservation
from consensus_env.rewards import DEFAULT_CONTROL_COST, REWARDS, compute_reward
from consensus_env.scenarios import _OVERRIDES as SCENARIO_OVERRIDES
from consensus_env.scenarios import Scenario, make_scenario

STATE_CLIP = 1e15
#: Largest ``control_cost``: ``c a^2 <= c`` must fit the float32 rewards of the SB3 adapter.
MAX_CONTROL_COST = 1e30
HISTORY_LENGTH = 200
AGENT_PREFIX = "agent_"

#: Environment options (everything else in ``**options`` is a scenario override) and defaults.
ENV_OPTIONS: dict[str, Any] = {
    "prev_action": False,
    "time_feature": False,
    "graph_obs": False,
    "reward": "local",
    "control_cost": DEFAULT_CONTROL_COST,
    "obs_dtype": np.float32,
    "method": "auto",
    "substeps": 1,
}

IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]
#: :meth:`BatchedConsensusEnv.step_observe`: obs, rewards, terminated, truncated, done, any_done.
StepObserved = tuple[NDArray[Any], NDArray[np.floating[Any]], BoolArray, BoolArray, BoolArray, bool]


@dataclass(frozen=True)
class EnvOptions:
    """Validated environment options (see the env docstrings' *Arguments* table)."""

    prev_action: bool = False
    time_feature: bool = False
    graph_obs: bool = False
    reward: str = "local"
    control_cost: float = DEFAULT_CONTROL_COST
    obs_dtype: np.dtype[Any] = field(default_factory=lambda: np.dtype(np.float32))
    method: str = "auto"
    substeps: int = 1

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> EnvOptions:
        kw = {**ENV_OPTIONS, **kwargs}
        for name in ("prev_action", "time_feature", "graph_obs"):
            if not isinstance(kw[name], (bool, np.bool_)):
                raise InvalidParameterError(f"{name}: must be True or False, got {kw[name]!r}")
        if kw["reward"] not in REWARDS:
            raise InvalidParameterError(f"reward: must be one of {list(REWARDS)}, got {kw['reward']!r}")
        c = kw["control_cost"]
        if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)) or not (
                math.isfinite(c) and 0 <= c <= MAX_CONTROL_COST):
            raise InvalidParameterError(f"control_cost: must be a number in [0, {MAX_CONTROL_COST:g}] "
                                        f"(rewards must fit float32), got {c!r}")
        try:
            dtype = np.dtype(kw["obs_dtype"])
        except TypeError:
            dtype = None
        if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise InvalidParameterError(f"obs_dtype: must be float32 or float64, got {kw['obs_dtype']!r}")
        if kw["method"] not in METHODS:
            raise InvalidParameterError(f"method: must be one of {list(METHODS)}, got {kw['method']!r}")
        s = kw["substeps"]
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 1:
            raise InvalidParameterError(f"substeps: must be an int >= 1, got {s!r}")
        return cls(bool(kw["prev_action"]), bool(kw["time_feature"]), bool(kw["graph_obs"]), kw["reward"],
                   float(c), dtype, kw["method"], int(s))


def resolve_scenario(scenario: Scenario | str, overrides: dict[str, Any]) -> Scenario:
    """A :class:`Scenario` from a registered name or an instance, with ``overrides`` applied."""
    if isinstance(scenario, Scenario):
        return scenario.replace(**overrides) if overrides else scenario
    if isinstance(scenario, str):
        return make_scenario(scenario, **overrides)
    raise InvalidParameterError(
        f"scenario: must be a registered name (see list_scenarios()) or a Scenario, got {scenario!r}"
    )


def check_max_cycles(value: Any, dt: float = 1.0) -> int:
    """``max_cycles`` as an int ``>= 1`` whose episode length ``max_cycles * dt`` is finite."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidParameterError(f"max_cycles: must be an int >= 1, got {value!r}")
    if not math.isfinite(float(value) * dt):
        raise InvalidParameterError(f"max_cycles, dt: the episode length max_cycles * dt = {value} * {dt:g} "
                                    f"s overflows; allowed: max_cycles * dt <= {np.finfo(np.float64).max:g}")
    return int(value)


#: The options ``reset(options=...)`` accepts (none so far: an episode is set by its seed).
RESET_OPTIONS: tuple[str, ...] = ()


def check_reset_options(options: Any, where: str, strict: bool = True) -> dict[str, Any]:
    """``options`` of a ``reset`` as a dict, or a typed error: ``None`` or a dict whose keys are
    :data:`RESET_OPTIONS`. An unknown key raises UnknownParameterError naming the allowed ones;
    with ``strict=False`` it is ignored (PettingZoo's API test passes ``options={"options": 1}``
    and requires ``reset`` to accept it without a warning)."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InvalidParameterError(f"options: must be None or a dict, got {type(options).__name__}")
    if strict:
        reject_unknown(options, RESET_OPTIONS, f"{where}.reset(options=...)")
    return {k: v for k, v in options.items() if k in RESET_OPTIONS}


def check_render_mode(render_mode: Any, allowed: list[str]) -> str | None:
    if render_mode is not None and render_mode not in allowed:
        raise InvalidParameterError(f"render_mode: must be None or one of {allowed}, got {render_mode!r}")
    return None if render_mode is None else str(render_mode)


def real_array(action: Any, what: str) -> NDArray[Any]:
    """``action`` as an array of real numbers in its own dtype, or :class:`InvalidActionError`
    naming ``what``: only real numbers (int or float scalars and arrays) are actions; bools,
    complex numbers, strings and other objects (``None`` included) are rejected, not coerced, and
    so is a tensor numpy cannot read (one that requires grad, or on a GPU)."""
    if type(action) is np.ndarray and action.dtype.kind in "fiu":  # the common case, without asarray
        return action
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError, RuntimeError) as exc:  # ragged sequences; torch: requires grad, cuda
        if "Tensor" in type(action).__name__ or "Tensor" in str(exc):
            raise InvalidActionError(f"{what}: must be real numbers; got a tensor numpy cannot read "
                                     f"({str(exc).splitlines()[0]}); pass tensor.detach().cpu()") from None
        raw = None
    if raw is None or raw.dtype.kind not in "fiu":
        dtype = "" if raw is None else f" (dtype {raw.dtype})"
        raise InvalidActionError(f"{what}: must be real numbers (int or float), got {action!r}{dtype}")
    return raw


class TrajectoryBuffer:
    """Ring buffer of the last ``length`` states of ``B`` rows, for rendering.

    Arrays ``t (L, B)``, ``x, r (L, B, n)``; each row remembers how many entries belong to its
    current episode.
    """

    def __init__(self, batch_size: int, n: int, length: int = HISTORY_LENGTH) -> None:
        self.length = length
        self.t = np.zeros((length, batch_size))
        self.x = np.zeros((length, batch_size, n))
        self.r = np.zeros((length, batch_size, n))
        self.count = np.zeros(batch_size, dtype=np.intp)
        self.pos = 0

    def push(self, t: NDArray[Any], x: NDArray[Any], r: NDArray[Any]) -> None:
        """Append the states of all rows: ``t (B,)``, ``x, r (B, n)``."""
        self.t[self.pos], self.x[self.pos], self.r[self.pos] = t, x, r
        self.pos = (self.pos + 1) % self.length
        self.count = np.minimum(self.count + 1, self.length)

    def restart(self, rows: IntArray, t: NDArray[Any], x: NDArray[Any], r: NDArray[Any]) -> None:
        """Start new episodes in ``rows``: their history becomes the single latest entry."""
        last = (self.pos - 1) % self.length
        self.t[last, rows], self.x[last, rows], self.r[last, rows] = t, x, r
        self.count[rows] = 1

    def row(self, b: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Row ``b``'s history in time order: ``t (k,)``, ``x, r (k, n)``."""
        k = int(self.count[b])
        idx = (self.pos - k + np.arange(k)) % self.length
        return self.t[idx, b], self.x[idx, b], self.r[idx, b]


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
        **options: environment options (:data:`ENV_OPTIONS`) and scenario overrides (any
            keyword of :func:`make_scenario`).

    Attributes (public, read by controllers): ``scenario``, ``dt``, ``max_cycles``, ``u_max``,
    ``observation_builder``, ``core``; plus ``n`` (agents), ``agents`` (names), ``steps (B,)``,
    ``x0 (B, n)``, ``prev_action (B, n)`` (the clipped previous actions, a fresh copy per read),
    ``rngs`` (one generator
    per row), ``obs_size`` and ``obs_slices`` (name -> slice of one agent's observation: the
    :class:`LocalObservation` fields, then with ``graph_obs`` ``nbr_index``, ``edge_weight``,
    ``agent_index``), the cached spaces ``agent_observation_space``, ``agent_action_space``,
    ``state_space``, and ``history`` (only once rendering is enabled).
    """

    def __init__(self, scenario: Scenario | str = "paper-a", *, batch_size: int = 1, dt: float = 0.01,
                 max_cycles: int = 1000, where: str = "BatchedConsensusEnv", reward_dtype: Any = np.float64,
                 agent_rows: bool = False, **options: Any) -> None:
        reject_unknown(options, (*ENV_OPTIONS, *SCENARIO_OVERRIDES), where)
        self._where = where
        if reward_dtype not in (np.float64, np.float32, "float64", "float32"):
            raise InvalidParameterError(f"reward_dtype: must be np.float64 or np.float32, "
                                        f"got {reward_dtype!r}")
        self._reward_dtype = np.dtype(reward_dtype)
        if not isinstance(agent_rows, (bool, np.bool_)):
            raise InvalidParameterError(f"agent_rows: must be True or False, got {agent_rows!r}")
        self._agent_rows = bool(agent_rows)
        env_kwargs = {k: options.pop(k) for k in list(options) if k in ENV_OPTIONS}
        self.options = EnvOptions.from_kwargs(env_kwargs)
        self.scenario = sc = resolve_scenario(scenario, options)
        opts = self.options
        self.core = make_core(sc, batch_size, dt, opts.method, substeps=opts.substeps)
        self._max_cycles = check_max_cycles(max_cycles, self.core.dt)
        self.batch_size = self.core.batch_size
        self.dt = self.core.dt
        self.u_max = float(sc.u_max)
        self.n = n = sc.n_agents
        self.agents: tuple[str, ...] = tuple(f"{AGENT_PREFIX}{i}" for i in range(n))
        self.observation_builder = LocalObservation(sc.graph, prev_action=opts.prev_action,
                                                    time_feature=opts.time_feature, dtype=opts.obs_dtype)
        self.state_bound = min(float(sc.divergence_bound), STATE_CLIP)
        self.conditions: NetworkConditions | None = None  # link failures, imperfect information
        if NetworkConditions.active(sc):
            self.conditions = NetworkConditions(sc, self.core, bound=self.state_bound)
        b = self.batch_size
        self.steps = np.zeros(b, dtype=np.int64)
        self.x0 = np.zeros((b, n))
        self._x0_mean = np.zeros((b, 1))
        self._prev_action = np.zeros((b, n))
        self.rngs: list[np.random.Generator | None] = [None] * b
        self._started = np.zeros(b, dtype=bool)  # rows reset at least once
        self._all_started = False
        self.history: TrajectoryBuffer | None = None
        self._renderer: Any = None
        self._xc = np.zeros((b, n))
        # (block, k): the metrics (dis, trk, fin) of the state are block[k:k + 3], each (B,)
        self._metrics_cache: tuple[NDArray[np.float64], int] | None = None
        self._rc = np.zeros((b, n))
        # the fused step's constants (updated with max_cycles) and the step itself, bound on first use
        self._fused_constants = np.array([self.state_bound, opts.control_cost, self.horizon, self._max_cycles,
                                          self.u_max, opts.prev_action, opts.time_feature], dtype=np.float64)
        self._fused: kernels.FusedEnvStep | bool | None = None  # False: the fused step does not apply
        self._build_spaces()

    # ------------------------------------------------------------------ copy and pickle
    def __getstate__(self) -> dict[str, Any]:
        """The engine's state without its compiled step (bound to this engine's arrays), the
        step's scratch and the renderer: a copy or an unpickled engine binds its own on first use
        and continues bit for bit as this one."""
        state = self.__dict__.copy()
        for key in ("_fused_xc", "_fused_rc", "_fused_ac"):
            state.pop(key, None)
        for key in ("_xc", "_rc", "_prev_action"):  # (may be the fused step's scratch: detach them)
            state[key] = state[key].copy()
        state["_fused"] = None
        state["_renderer"] = None
        return state

    # ------------------------------------------------------------------ spaces
    def _build_spaces(self) -> None:
        dtype = self.options.obs_dtype
        builder = self.observation_builder
        graph, n, d = self.scenario.graph, self.n, builder.max_degree
        self.obs_slices: dict[str, slice] = dict(builder.slices)
        self._graph_block: NDArray[Any] | None = None
        size = builder.size
        if self.options.graph_obs:
            weight = np.zeros((n, d))
            weight[graph.row, graph.slot] = self.scenario.xi_array()[graph.undirected_index]
            # (n, 2D + 1): neighbour indices (-1 padding), xi per slot (0 padding), own index
            block = np.concatenate([graph.neighbor_table.astype(np.float64), weight,
                                    np.arange(n, dtype=np.float64)[:, None]], axis=1)
            self._graph_block = block.astype(dtype)
            self.obs_slices.update(nbr_index=slice(size, size + d), edge_weight=slice(size + d, size + 2 * d),
                                   agent_index=slice(size + 2 * d, size + 2 * d + 1))
            size += 2 * d + 1
        self.obs_size = size
        sl, bound = self.obs_slices, self.state_bound
        low, high = np.full(size, -bound), np.full(size, bound)
        low[sl["e"]], high[sl["e"]] = -2 * bound, 2 * bound
        ranges = {"mask": (0.0, 1.0), "prev_u": (-1.0, 1.0), "time": (0.0, 1.0),
                  "nbr_index": (-1.0, n - 1.0), "agent_index": (0.0, n - 1.0),
                  "edge_weight": (0.0, float(self.scenario.xi_array().max()))}
        for key, (lo, hi) in ranges.items():
            if key in sl:
                low[sl[key]], high[sl[key]] = lo, hi
        self.obs_low, self.obs_high = low.astype(dtype), high.astype(dtype)
        self.agent_observation_space = gymnasium.spaces.Box(self.obs_low, self.obs_high, dtype=dtype)
        self.agent_action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)
        sb = np.full(2 * n, bound).astype(dtype)
        self.state_space = gymnasium.spaces.Box(-sb, sb, dtype=dtype)

    def new_agent_action_space(self) -> gymnasium.spaces.Box:
        """A fresh ``Box(-1, 1, (1,), float32)`` (one object per agent, each seeded separately)."""
        return gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    # ------------------------------------------------------------------ properties
    @property
    def max_cycles(self) -> int:
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._max_cycles = check_max_cycles(value, self.dt)
        self._fused_constants[2:4] = self.horizon, self._max_cycles

    @property
    def prev_action(self) -> NDArray[np.float64]:
        """The clipped actions of the last step ``(B, n)`` (0 after a reset): a fresh copy."""
        return self._prev_action.copy()

    @property
    def horizon(self) -> float:
        """Episode length ``max_cycles * dt`` in seconds (the time feature is ``t / horizon``)."""
        return self._max_cycles * self.dt

    # ------------------------------------------------------------------ seeding and reset
    def seed_rows(self, rows: IntArray | range, seeds: list[int | None]) -> None:
        """Give row ``rows[k]`` a fresh generator seeded ``seeds[k]``; ``None`` keeps the current one."""
        for b, seed in zip(rows, seeds, strict=True):
            if seed is None:
                continue
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise InvalidParameterError(f"seed: must be None or an int >= 0, got {seed!r}")
            self.rngs[b] = seeding.np_random(int(seed))[0]

    def reset_options(self, options: Any, strict: bool = True) -> dict[str, Any]:
        """The shells' ``reset(options=...)``, validated (:func:`check_reset_options`)."""
        return check_reset_options(options, self._where, strict)

    def rng(self, b: int) -> np.random.Generator:
        """Row ``b``'s generator (created from fresh entropy on first use)."""
        g = self.rngs[b]
        if g is None:
            g = self.rngs[b] = seeding.np_random(None)[0]
        return g

    def reset_rows(self, rows: IntArray) -> None:
        """Start new episodes in ``rows (k,)``, each drawn from its row's own generator."""
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        draws = [self.scenario.sample(self.rng(int(b))) for b in rows]
        x0 = np.stack([d[0] for d in draws])
        self.core.reset_rows(rows, x0, [d[1] for d in draws])
        if not self._all_started:
            self._started[rows] = True
            self._all_started = bool(self._started.all())
        self.steps[rows] = 0
        self.x0[rows] = x0
        self._x0_mean[rows] = np.add.reduce(x0, axis=1, keepdims=True) / self.n
        self._prev_action[rows] = 0.0
        self._sync()
        if self.conditions is not None:
            self.conditions.reset_rows(rows, [self.rng(int(b)) for b in rows], self._xc[rows], self._rc[rows])
        if self.history is not None:
            self.history.restart(rows, self.core.t[rows], self._xc[rows], self._rc[rows])

    def _sync(self) -> None:
        bound = self.state_bound
        self._metrics_cache = None
        if kernels.AVAILABLE:  # one compiled pass (consensus_env.kernels), same values
            self._xc, self._rc = kernels.clip_states(self.core.x, self.core.r, bound)
            return
        # np.minimum/np.maximum: np.clip's Python wrapper costs more
        self._xc = np.minimum(np.maximum(self.core.x, -bound), bound)
        self._rc = np.minimum(np.maximum(self.core.r, -bound), bound)

    # ------------------------------------------------------------------ step
    def step(self, actions: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Advance all rows one step under normalised actions ``(B, n)`` (already validated finite).

        Actions (any real dtype, taken as float64) are clipped to ``[-1, 1]`` and applied as
        ``u = u_max a``. Returns rewards
        ``(B, n)``, ``terminated (B,)`` (diverged) and ``truncated (B,)`` (``max_cycles`` reached).
        """
        self._check_started()
        a = np.minimum(np.maximum(np.asarray(actions, dtype=np.float64), -1.0), 1.0)
        cond = self.conditions
        live = None if cond is None else np.flatnonzero((self.steps < self._max_cycles) & ~self.core.diverged)
        self.core.step(a * self.u_max)
        self.steps += 1
        self._prev_action = a
        return self._after_core_step(a, live)

    def step_observe(self, actions: NDArray[Any]) -> StepObserved:
        """:meth:`step` then :meth:`observe` of all rows: ``(obs, rewards, terminated, truncated,
        done, any_done)`` with rewards ``(B, n)`` in the env's ``reward_dtype``, ``done =
        terminated | truncated (B,)`` (possibly the same array as ``truncated``: read it, do not
        write it) and ``any_done = done.any()``; all fresh arrays (with ``agent_rows``, obs
        ``(B n, S)`` and rewards ``(B n,)``).

        One compiled call (:meth:`consensus_env.kernels.CompiledStep.bind_env`: the actions, the
        core step, the step counter, the post-step pass and the observations) when the kernels
        can fuse them (numba backend, no network conditions, local reward); else the two calls.
        The same values either way (tested). A non-finite action raises
        :class:`InvalidActionError` naming its environment row and agent, before any state changes
        (the environments leave this check to it).
        """
        fused = self._fused if self._fused is not None else self._bind_fused()
        if isinstance(fused, bool):  # (False: the fused step does not apply)
            a = self._by_row(actions)
            self.check_finite(a)  # (the fused step checks in its own pass)
            return self._observed(*self.step(a))
        if not self._all_started:
            self._check_started()
        core = self.core
        xr, rewards, rows, flags, obs, bad, oob, ended = fused(
            np.ascontiguousarray(actions), core.x, core.r, core.t, self.steps)  # steps += 1, in place
        if bad:  # (the fused step wrote nothing)
            self.check_finite(self._by_row(actions))  # names the environment row and agent
            raise InvalidActionError("u: inputs must be finite, got NaN or inf")
        a = self._prev_action = self._fused_ac  # (rewritten in place by every fused step)
        if oob or core.any_diverged:  # the guard changes rows: everything from the guarded state, as step()
            core.commit(xr[0], xr[1], rows[0], flags[0], oob)
            return self._observed(*self._after_core_step(a, None))
        core.commit(xr[0], xr[1], rows[0])
        self._xc, self._rc = self._fused_xc, self._fused_rc
        self._metrics_cache = (rows, 1)  # (dis, trk, fin) are rows 1..3
        if self.history is not None:
            self.history.push(core.t, self._xc, self._rc)
        if self._graph_block is not None:
            obs = self._with_graph_block(obs)
        truncated = flags[2]  # no row terminated, so done is truncated (the same array)
        return obs, rewards, flags[1], truncated, truncated, ended > 0

    def _by_row(self, actions: NDArray[Any]) -> NDArray[Any]:
        """The actions of :meth:`step_observe` as ``(B, n)``."""
        a = np.asarray(actions)
        return a.reshape(self.batch_size, self.n) if self._agent_rows else a

    def _observed(self, rewards: NDArray[np.float64], terminated: NDArray[np.bool_],
                  truncated: NDArray[np.bool_]) -> StepObserved:
        done = terminated | truncated
        obs, rew = self.observe(), rewards.astype(self._reward_dtype, copy=False)
        if self._agent_rows:
            obs, rew = obs.reshape(self.batch_size * self.n, -1), rew.reshape(-1)
        return obs, rew, terminated, truncated, done, bool(done.any())

    def _bind_fused(self) -> kernels.FusedEnvStep | bool:
        """The fused step of :meth:`step_observe`, bound once, or False where it does not apply."""
        o = self.options
        fused: kernels.FusedEnvStep | bool = False
        if (kernels.AVAILABLE and self.core.backend == "numba" and self.conditions is None
                and o.reward == "local"):
            b, n = self.batch_size, self.n
            # the internal arrays of the fused step, overwritten in place at every step (the fresh
            # outputs are what is handed out): u and the clipped states, the clipped actions
            work = np.zeros((3, b, n), self.core.dtype)
            self._fused_xc, self._fused_rc = work[1], work[2]
            self._fused_ac = np.zeros((b, n))
            builder = self.observation_builder
            fused = self.core.compiled_step().bind_env(
                env=self._fused_constants, x0_mean=self._x0_mean, table=builder.table, mask=builder.mask,
                obs_size=builder.size, obs_dtype=o.obs_dtype, reward_dtype=self._reward_dtype, work=work,
                ac=self._fused_ac, agent_rows=self._agent_rows)
        self._fused = fused
        return fused

    def _check_started(self) -> None:
        if not self._all_started:
            never = np.flatnonzero(~self._started).tolist()
            raise EpisodeEndedError(f"step: no episode is running (environment rows {never} were never "
                                    "reset); call reset()")

    def _after_core_step(self, a: NDArray[np.float64], live: IntArray | None
                         ) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
        """Everything after the core step of :meth:`step` (clip, conditions, history, rewards)."""
        o = self.options
        cond = self.conditions
        if kernels.AVAILABLE and cond is None and o.reward == "local":
            # one compiled pass: clip, local reward and the metrics (kept for metrics()/info() until
            # the state changes); the values of _sync, compute_reward and metrics()
            self._xc, self._rc, rewards, *cache = kernels.post_step(
                self.core.x, self.core.r, a, self._x0_mean, self.state_bound, o.control_cost)
            self._metrics_cache = (np.stack(cache), 0)
            if self.history is not None:
                self.history.push(self.core.t, self._xc, self._rc)
            return rewards, self.core.diverged.copy(), self.steps >= self._max_cycles
        self._sync()
        if cond is not None and live is not None:  # ended rows (awaiting reset) draw nothing
            cond.after_step(live, [self.rng(int(b)) for b in live], self._xc, self._rc)
        if self.history is not None:
            self.history.push(self.core.t, self._xc, self._rc)
        rewards = compute_reward(o.reward, self._xc, self._rc, a, o.control_cost)
        return rewards, self.core.diverged.copy(), self.steps >= self._max_cycles

    # ------------------------------------------------------------------ views
    def observe(self, rows: IntArray | None = None) -> NDArray[Any]:
        """Local observations ``(k, n, obs_size)`` of ``rows`` (all rows if ``None``), fresh."""
        x, r, t, u = self._xc, self._rc, self.core.t, self._prev_action
        if rows is not None:
            x, r, t, u = x[rows], r[rows], t[rows], u[rows]
        h = self.horizon
        kw: dict[str, Any] = {"t": np.minimum(t, h), "horizon": h,
                              "prev_action": u if self.options.prev_action else None}
        if self.conditions is None:
            obs = self.observation_builder.build(x, r, **kw)
        else:
            obs = self.conditions.observe(self.observation_builder, x, r,
                                          slice(None) if rows is None else rows, **kw)
        return self._with_graph_block(obs)

    def _with_graph_block(self, obs: NDArray[Any]) -> NDArray[Any]:
        if self._graph_block is None:
            return obs
        if obs.ndim == 2:  # (agent_rows: B n rows)
            return np.concatenate([obs, np.tile(self._graph_block, (obs.shape[0] // self.n, 1))], axis=1)
        block = np.broadcast_to(self._graph_block, (obs.shape[0], *self._graph_block.shape))
        return np.concatenate([obs, block], axis=2)

    def state(self, b: int = 0) -> NDArray[Any]:
        """Global state of row ``b``: ``(2n,)`` = ``[x, r]`` (clipped), in the observation dtype."""
        return np.concatenate([self._xc[b], self._rc[b]]).astype(self.options.obs_dtype)

    def metrics(self, rows: IntArray | slice = slice(None)) -> dict[str, NDArray[Any]]:
        """Consensus metrics of ``rows``, arrays ``(k,)``: ``t`` (s), ``disagreement``
        ``||x - mean(x)||``, ``tracking_error`` ``||x - r||``, ``final_error``
        ``max_i |x_i - mean(x(0))|`` (the paper's final error, so far), ``diverged``.

        The formulas of :mod:`consensus_env.metrics`, written with bare ufunc reductions
        because they run on every step (tests check them against that module)."""
        x, r = self._xc[rows], self._rc[rows]
        if self._metrics_cache is not None:  # computed by the step's compiled pass
            block, k = self._metrics_cache
            dis, trk, fin = (block[k + m][rows].copy() for m in range(3))
        elif kernels.AVAILABLE:  # one compiled pass (consensus_env.kernels), sums in agent order
            dis, trk, fin = kernels.consensus_metrics(x, r, self._x0_mean[rows])
        else:
            d = x - np.add.reduce(x, axis=1, keepdims=True) / self.n
            e = x - r
            dis, trk = np.sqrt(np.add.reduce(d * d, axis=1)), np.sqrt(np.add.reduce(e * e, axis=1))
            fin = np.maximum.reduce(np.abs(x - self._x0_mean[rows]), axis=1)
        out = {
            "t": self.core.t[rows].copy(),
            "disagreement": dis,
            "tracking_error": trk,
            "final_error": fin,
            "diverged": self.core.diverged[rows].copy(),
        }
        if self.conditions is not None:
            out.update(self.conditions.stats(rows))
        return out

    def info(self, b: int = 0) -> dict[str, Any]:
        """Row ``b``'s :meth:`metrics` as Python scalars (single-env infos); the same
        operations on one row, so the values are bit-identical to ``metrics()[key][b]``."""
        if self._metrics_cache is not None:  # computed by the step's compiled pass
            block, k = self._metrics_cache
            dis, trk, fin = (float(block[k + m, b]) for m in range(3))
        elif kernels.AVAILABLE:  # the kernel metrics() uses, on one row
            dis, trk, fin = (float(v[0]) for v in kernels.consensus_metrics(
                self._xc[b:b + 1], self._rc[b:b + 1], self._x0_mean[b:b + 1]))
        else:
            x, r = self._xc[b], self._rc[b]
            d = x - np.add.reduce(x) / self.n
            e = x - r
            dis, trk = float(np.sqrt(np.add.reduce(d * d))), float(np.sqrt(np.add.reduce(e * e)))
            fin = float(np.maximum.reduce(np.abs(x - self._x0_mean[b, 0])))
        return {
            "t": float(self.core.t[b]),
            "disagreement": dis,
            "tracking_error": trk,
            "final_error": fin,
            "diverged": bool(self.core.diverged[b]),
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
        :meth:`real_array`)."""
        return self.real_array(action, what).astype(np.float64, copy=False)

    def real_array(self, action: Any, what: str) -> NDArray[Any]:
        """:func:`real_array` (``action`` as an array of real numbers, or InvalidActionError)."""
        return real_array(action, what)

    # ------------------------------------------------------------------ rendering
    def enable_history(self) -> TrajectoryBuffer:
        """Start recording the recent states of every row (needed for rendering)."""
        if self.history is None:
            self.history = TrajectoryBuffer(self.batch_size, self.n)
            self.history.restart(np.arange(self.batch_size), self.core.t, self._xc, self._rc)
        return self.history

    def render(self, b: int, mode: str) -> NDArray[np.uint8] | None:
        """Draw row ``b``: an RGB frame for ``mode="rgb_array"``, a window for ``"human"``."""
        from consensus_env.envs.render import ConsensusRenderer

        history = self.enable_history()
        if self._renderer is None or self._renderer.mode != mode:
            self.close()
            self._renderer = ConsensusRenderer(self.scenario.graph, mode=mode, title=self.scenario.name)
        t, x, r = history.row(b)
        frame: NDArray[np.uint8] | None = self._renderer.draw(t, x, r, target=float(self.x0[b].mean()))
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class EngineView:
    """The env contract (``scenario``, ``dt``, ``max_cycles``, ``u_max``, ``observation_builder``,
    ``core``) of a shell over a :class:`BatchedConsensusEnv` held in ``_engine``."""

    _engine: BatchedConsensusEnv

    @property
    def scenario(self) -> Scenario:
        """The :class:`Scenario` (graph, coefficient model, initial states)."""
        return self._engine.scenario

    @property
    def dt(self) -> float:
        """Step length in seconds."""
        return self._engine.dt

    @property
    def max_cycles(self) -> int:
        """Steps per episode; the episode is truncated after this many steps."""
        return self._engine.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._engine.max_cycles = value

    @property
    def u_max(self) -> float:
        """Actuator limit: action ``a`` in ``[-1, 1]`` applies ``u = u_max * a``."""
        return self._engine.u_max

    @property
    def observation_builder(self) -> LocalObservation:
        """The layout of each agent's local observation."""
        return self._engine.observation_builder

    @property
    def obs_slices(self) -> dict[str, slice]:
        """Field name -> slice of one agent's observation (``observation_builder.slices``, plus
        ``nbr_index``, ``edge_weight``, ``agent_index`` with ``graph_obs``)."""
        return self._engine.obs_slices

    @property
    def core(self) -> ConsensusCore:
        """PRIVILEGED: the dynamics core (true state and coefficients); only the oracle reads it."""
        return self._engine.core


class SingleEnvView(EngineView):
    """:class:`EngineView` of a single (B = 1) env: ``render`` and ``close`` of row 0."""

    render_mode: str | None

    def render(self) -> NDArray[np.uint8] | None:
        """An RGB frame ``(H, W, 3)`` for ``"rgb_array"``; draws a window for ``"human"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("You are calling render method without specifying any render mode.")
            return None
        return self._engine.render(0, self.render_mode)

    def close(self) -> None:
        self._engine.close()
