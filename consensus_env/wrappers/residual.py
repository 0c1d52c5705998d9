"""Residual learning: a learned, bounded correction on top of a classical controller.

The learner acts on top of a base controller (the benchmark's ``adaptive-tuned``) that runs on
the task's ``"controller"`` interface (plain float64 observations, ``u = u_max a``):

    u_i = clip(u_base,i + bound * action_gain * s_i * a_i, -u_max, u_max),   a_i in [-1, 1],

``s_i`` the agent's scale (:func:`~consensus_env.observations.local_scale`, ``env.obs_scale``),
so a correction means the same in every instance's units, and the action sent to the engine is
``clip(u / u_max, -1, 1)`` (computed as ``clip(a_base + bound action_gain s_i a_i / u_max, -1, 1)``:
with ``a = 0`` it is the base controller's own action, bit for bit).

What the learner reads: the task's learner features, built by the env's own observation code
(:meth:`LocalObservation.rescale` of the plain values with ``env.obs_scale``; the previous action
is the learner's own last ``a``, the time ``t / T``), followed by one extra feature,
``"base_action" = clip(u_base,i / (action_gain s_i), -1e3, 1e3)``: the base input in the units
of the learner's action.

Three pieces share one implementation (:class:`ResidualInterface`), so a residual policy scores
exactly as it trained:

* :class:`ResidualPolicy`: the composition as a controller (``reset`` / ``predict`` on the
  controller interface's observations): what evaluation runs
  (:func:`consensus_env.benchmark.run_episodes` on ``task.make_env_kwargs("controller")``). A saved
  residual policy (:mod:`consensus_env.policies`, ``interface="residual"``) binds to the interface
  itself, which shows what binding checks (``interface``, ``residual``, the scale-free
  ``observation_builder``, ``action_gain``, ``obs_slices`` with ``"base_action"``)::

      iface = ResidualInterface(env, base(env), bound=0.5, base_name="adaptive-tuned")
      controller = ResidualPolicy(iface, saved.bind(iface))

* :class:`ResidualEnv`: the engine's ``B n`` agent rows with the features as observations and the
  corrections as actions, finished episodes restarted in the same step: what a learner trains on
  (``reset() -> obs (B n, S)``; ``step(a (B n,)) -> (obs, rewards (B n,), terminated (B,),
  truncated (B,), done (B,))``);
* :class:`ResidualInterface`: the features and the composition themselves.

Any learner can use it. The native learner (``training.native``, ``PPOConfig(residual=True)``)
trains on :class:`ResidualEnv`; an SB3 user wraps :class:`ResidualEnv` in a ``VecEnv`` whose
``step_wait`` returns ``obs, rewards, done.repeat(n), infos`` (rows ``b n + i`` as
:class:`~consensus_env.wrappers.sb3.SharedPolicyVecEnv`), trains ``PPO("MlpPolicy", venv)`` on
it, and evaluates ``ResidualPolicy(ResidualInterface(env, base(env), ...), learned)`` with
``learned.predict`` the model's ``predict``. The base controller comes from the caller (this
package does not import ``baselines``): ``baselines.tuned.baseline_factory("adaptive-tuned", task)(engine)``.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.envs.engine import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import SCALE_FREE_CLIP, LocalObservation

FloatArray = NDArray[np.float64]
#: The names of the features the residual interface appends to the learner's observation.
RESIDUAL_EXTRAS: tuple[str, ...] = ("base_action",)


def _positive(name: str, value: Any) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not ok or not (np.isfinite(value) and value > 0):
        raise InvalidParameterError(f"{name}: must be a finite number > 0, got {value!r}")
    return float(value)


class ResidualInterface:
    """The residual features and the composition of the actions (module docstring).

    Args:
        env: the controller-interface engine (or an env-like object with its ``observation_builder``
            (plain values), ``obs_scale (B, n)``, ``core.t (B,)``, ``horizon``, ``u_max``): the
            base controller acts in it.
        base: the base controller (``reset()``, ``predict(obs, state, episode_start,
            deterministic)`` on ``env``'s observations).
        bound: the correction's bound, in units of ``action_gain s_i``.
        action_gain: ``kappa`` of the learner's action scale ``kappa s_i`` (the task's).
        prev_action, time_feature: the learner's features hold its previous action and ``t / T``
            (the task's options).
        base_name: the base controller's name (``"adaptive-tuned"``), for :attr:`residual`.

    Attributes (what a saved policy's binding reads): ``interface`` (``"residual"``),
    ``residual`` (``{"base": base_name, "bound": bound}``, ``None`` without a name),
    ``observation_builder`` (the learner's scale-free layout before the extras), ``obs_slices`` and
    ``obs_size`` (the features: that layout, then ``"base_action"``), ``action_gain``, ``scenario``,
    ``dt``.
    """

    interface = "residual"

    def __init__(self, env: Any, base: Any, *, bound: float, action_gain: float = 10.0,
                 prev_action: bool = True, time_feature: bool = True, base_name: str | None = None) -> None:
        plain = env.observation_builder
        if plain.scale_free:
            raise InvalidParameterError("env: the base controller needs the controller interface (plain "
                                        "observations, scale_free=False); use "
                                        "task.make_env_kwargs('controller')")
        if base is None:
            raise InvalidParameterError("base: need a controller (reset / predict), got None")
        self.env = env
        self.base = base
        self.bound = _positive("bound", bound)
        self.action_gain = _positive("action_gain", action_gain)
        self.n = int(plain.graph.n)
        self._plain_size = int(plain.size)
        #: the learner's features before the extras: the task's scale-free layout
        self.observation_builder = LocalObservation(plain.graph, prev_action=bool(prev_action),
                                                    time_feature=bool(time_feature), dtype=np.float32,
                                                    scale_free=True)
        self.extras = RESIDUAL_EXTRAS
        self.size = self.obs_size = self.observation_builder.size + len(self.extras)
        width = self.observation_builder.size
        self.obs_slices = {**self.observation_builder.slices,
                           **{name: slice(width + k, width + k + 1) for k, name in enumerate(self.extras)}}
        self.scenario = env.scenario
        self.dt = float(env.dt)
        self.base_name = base_name
        self.residual = None if base_name is None else {"base": str(base_name), "bound": self.bound}
        self._a_base: FloatArray | None = None
        self._prev: FloatArray | None = None
        self._scale: FloatArray | None = None

    def reset(self) -> None:
        """A new episode of every row: the base controller reset, the previous actions 0."""
        self.base.reset()
        self._a_base = self._prev = self._scale = None

    def features(self, observation: NDArray[Any], episode_start: NDArray[Any] | None = None
                 ) -> NDArray[np.float32]:
        """The learner's features ``(B n, size)`` float32 from the controller interface's
        observations ``(B n, S)``; calls the base controller once (one control step) and keeps its
        action for :meth:`compose`. ``episode_start (B n,)``: rows whose episode starts (their
        previous action reads 0; the base controller restarts them)."""
        obs = np.asarray(observation, dtype=np.float64)
        rows = obs.shape[0]
        if obs.ndim != 2 or obs.shape[1] != self._plain_size or rows % self.n:
            raise InvalidParameterError(f"observation: must have shape (B * {self.n}, {self._plain_size}) "
                                        f"(rows = agents), got {obs.shape}")
        a_base, _ = self.base.predict(obs, episode_start=episode_start, deterministic=True)
        self._a_base = np.asarray(a_base, dtype=np.float64).reshape(rows)
        b = rows // self.n
        if self._prev is None or self._prev.shape != (rows,):
            self._prev = np.zeros(rows)
        if episode_start is not None:
            self._prev[np.asarray(episode_start, dtype=bool).reshape(rows)] = 0.0
        builder = self.observation_builder
        env = self.env
        full = np.zeros((b, self.n, builder.size))
        full[:, :, :self._plain_size] = obs.reshape(b, self.n, -1)
        if builder.prev_action:
            full[:, :, builder.slices["prev_u"].start] = self._prev.reshape(b, self.n)
        if builder.time_feature:
            h = float(env.horizon)
            full[:, :, builder.slices["time"].start] = (np.minimum(env.core.t, h) / h)[:, None]
        scale = np.asarray(env.obs_scale, dtype=np.float64).reshape(b, self.n)
        self._scale = scale.reshape(rows)
        out = np.empty((rows, self.size), dtype=np.float32)
        out[:, :builder.size] = builder.rescale(full, scale).reshape(rows, -1)
        u_base = self._a_base * float(env.u_max)
        out[:, builder.size] = np.clip(u_base / (self.action_gain * self._scale), -SCALE_FREE_CLIP,
                                       SCALE_FREE_CLIP)
        return out

    def compose(self, actions: NDArray[Any]) -> FloatArray:
        """The engine's actions ``(B n,)`` for the learner's ``actions (B n,)`` (clipped to
        ``[-1, 1]``; they become the next features' previous action), on top of the base action
        of the last :meth:`features`."""
        if self._a_base is None or self._scale is None or self._prev is None:
            raise InvalidParameterError("compose: call features(observation) first (one call per step)")
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if a.shape != self._a_base.shape:
            raise InvalidParameterError(f"actions: must have {self._a_base.shape[0]} values (one per agent "
                                        f"row), got {a.shape[0]}")
        self._prev = a
        gain = self.bound * self.action_gain / float(self.env.u_max)
        return np.clip(self._a_base + gain * self._scale * a, -1.0, 1.0)


class ResidualPolicy:
    """The residual composition as a controller on the controller interface (module docstring).

    Args:
        interface: the :class:`ResidualInterface` of the env the policy acts in (its base controller
            built for that env).
        learned: the learner's policy on the residual features: ``reset()`` (optional) and
            ``predict(features (B n, size), state, episode_start, deterministic) -> (a (B n, 1), state)``
            (a saved policy: ``saved.bind(interface)``).
    """

    def __init__(self, interface: ResidualInterface, learned: Any) -> None:
        if not isinstance(interface, ResidualInterface):
            raise InvalidParameterError(f"interface: must be a ResidualInterface, "
                                        f"got {type(interface).__name__}")
        self.interface = interface
        self.learned = learned

    def reset(self) -> None:
        self.interface.reset()
        reset = getattr(self.learned, "reset", None)
        if reset is not None:
            reset()

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[FloatArray, Any]:
        """Actions ``(B n, 1)`` in ``[-1, 1]`` for the controller interface's observations ``(B n, S)``."""
        feats = self.interface.features(observation, episode_start)
        a, state = self.learned.predict(feats, state=state, episode_start=episode_start,
                                        deterministic=deterministic)
        return self.interface.compose(a).reshape(-1, 1), state


class ResidualEnv:
    """An engine's ``B n`` agent rows on the residual interface, for training (module docstring).

    Args:
        engine: a :class:`BatchedConsensusEnv` of the controller interface (seed its rows with
            ``engine.seed_rows`` before :meth:`reset`).
        base: the base controller built for ``engine``.
        **interface: :class:`ResidualInterface`'s keywords.

    Attributes: ``engine``, ``interface``, ``n``, ``batch_size``, ``rows`` (``B n``), ``size`` (the
    features' width), ``observation_builder`` (the learner's scale-free layout before the extras),
    ``obs_slices`` and ``extras`` (the features'); after a step, ``final``: ``None`` or ``(rows (k,),
    features (k n, size))``, the engine rows whose episode ended and the features of their final
    states (computed on a copy of the interface: bootstrapping a value at the time limit reads them).
    """

    final: tuple[NDArray[np.intp], NDArray[np.float32]] | None = None

    def __init__(self, engine: BatchedConsensusEnv, base: Any, **interface: Any) -> None:
        self.engine = engine
        self.interface = ResidualInterface(engine, base, **interface)
        self.n = engine.n
        self.batch_size = engine.batch_size
        self.rows = self.batch_size * self.n
        self.size = self.interface.size
        self.observation_builder = self.interface.observation_builder
        self.obs_slices = self.interface.obs_slices
        self.extras = self.interface.extras
        self._all = np.arange(self.batch_size)

    def reset(self) -> NDArray[np.float32]:
        """New episodes in every row; their features ``(B n, size)``."""
        eng = self.engine
        eng.reset_rows(self._all)
        self.interface.reset()
        return self.interface.features(eng.observe().reshape(self.rows, -1), np.ones(self.rows, dtype=bool))

    def step(self, actions: NDArray[Any]) -> tuple[NDArray[np.float32], NDArray[Any], NDArray[np.bool_],
                                                   NDArray[np.bool_], NDArray[np.bool_]]:
        """One step under the learner's ``actions (B n,)``; finished rows start new episodes, whose
        features the returned observations hold."""
        eng = self.engine
        step = eng.step_observe(self.interface.compose(actions))
        obs, rewards, terminated, truncated, done, any_done = step
        obs = obs.reshape(self.rows, -1)
        starts = None
        self.final = None
        if any_done:
            rows = np.flatnonzero(done)
            self.final = (rows, self._final_features(obs, rows))
            eng.reset_rows(rows)
            obs.reshape(self.batch_size, self.n, -1)[rows] = eng.observe(rows)
            starts = np.repeat(done, self.n)
        return (self.interface.features(obs, starts), np.asarray(rewards).reshape(-1), terminated, truncated,
                done)

    def _final_features(self, obs: NDArray[Any], rows: NDArray[np.intp]) -> NDArray[np.float32]:
        """The features ``(k n, size)`` of the ended rows' final states, from a copy of the interface
        (its base controller acts once more there; the training rows' own state is left as it is)."""
        peek = copy.deepcopy(self.interface)
        feats = peek.features(obs)
        return feats.reshape(self.batch_size, self.n, -1)[rows].reshape(len(rows) * self.n, -1)
