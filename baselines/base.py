"""The controller protocol shared by classical controllers and learned policies.

Every controller is built from an env (or an env-like object with the contract attributes
``scenario``, ``dt``, ``u_max``, ``observation_builder`` and, for privileged controllers,
``core``) and offers three calls:

* ``reset()`` — at episode start (clears internal state such as adaptive estimates);
* ``act(observations) -> actions`` — on the PettingZoo env's dicts ``agent -> obs``;
* ``predict(observation, state=None, episode_start=None, deterministic=True) -> (actions, state)``
  — SB3 style, on batched local observations: ``observation (rows, obs_dim)`` with
  ``rows = B * n`` (row ``b * n + i`` is agent ``i`` of copy ``b``); ``actions (rows, 1)``.

Actions are normalised: the env applies ``u = u_max * a`` with ``a`` in ``[-1, 1]``, so a
controller computing a physical input ``u`` returns ``clip(u / u_max, -1, 1)``.

Each ``predict`` call is one control step of length ``dt``: stateful controllers (the
adaptive one) first advance their internal state by ``dt`` from the observation, then act.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.core import ConsensusCore
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario, make_scenario
from consensus_env.simulate import Controller

FloatArray = NDArray[np.float64]

__all__ = ["BaseController", "ControlContext", "Policy", "agent_names", "make_context"]


Policy = Controller
"""What the evaluation needs from any policy, classical or learned: ``reset()`` and SB3's
``predict`` (the runtime-checkable :class:`consensus_env.simulate.Controller` protocol)."""


@dataclass
class ControlContext:
    """A minimal env-like object with the contract attributes, for building controllers
    without an env (``simulate``, the evaluation, tests). ``core`` may be ``None``."""

    scenario: Scenario
    dt: float
    max_cycles: int
    u_max: float
    observation_builder: LocalObservation
    core: ConsensusCore | None = None


def make_context(scenario: Scenario | str, *, dt: float = 0.01, max_cycles: int = 2000,
                 core: ConsensusCore | None = None, observation_builder: LocalObservation | None = None
                 ) -> ControlContext:
    """A :class:`ControlContext` for ``scenario`` (float64 observations, no optional features)."""
    sc = make_scenario(scenario) if isinstance(scenario, str) else scenario
    ob = observation_builder or LocalObservation(sc.graph, dtype=np.float64)
    return ControlContext(scenario=sc, dt=float(dt), max_cycles=int(max_cycles), u_max=float(sc.u_max),
                          observation_builder=ob, core=core)


def agent_names(n: int) -> list[str]:
    """The env's agent names ``agent_0 .. agent_{n-1}``."""
    return [f"agent_{i}" for i in range(n)]


def _positive_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InvalidParameterError(f"{name}: must be a number > 0, got {value!r}")
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise InvalidParameterError(f"{name}: must be a finite number > 0, got {value!r}")
    return v


class BaseController:
    """Common machinery: reads the env contract, validates observations, normalises actions.

    Subclasses implement :meth:`_control` returning the physical input ``u (B, n)`` from the
    observations reshaped to ``(B, n, obs_dim)`` (float64), and may override :meth:`reset`,
    :meth:`_reset_rows` and :meth:`_advance`.

    Attributes:
        scenario, graph, n (agents), dt (seconds), u_max, observation_builder: from the env.
        batch_size: ``B`` of the last ``predict`` (``None`` before the first call after reset).
    """

    privileged = False
    stateful = False
    """Stateful controllers refuse a change of batch size within an episode."""

    def __init__(self, env: Any) -> None:
        for attr in ("scenario", "dt", "u_max", "observation_builder"):
            if not hasattr(env, attr):
                raise InvalidParameterError(
                    f"env: must expose the contract attribute {attr!r} (scenario, dt, u_max, "
                    f"observation_builder); got {type(env).__name__} without it"
                )
        self._env = env
        self.scenario: Scenario = env.scenario
        self.graph = self.scenario.graph
        self.n = int(self.graph.n)
        self.dt = _positive_number("dt", env.dt)
        self._env_dt = self.dt
        self.u_max = _positive_number("u_max", env.u_max)
        self.observation_builder: LocalObservation = env.observation_builder
        self._core: ConsensusCore | None = None
        self.batch_size: int | None = None
        sl = self.observation_builder.slices
        self._ix = sl["x"].start
        self._ie = sl["e"].start
        self._sx_nbr = sl["x_nbr"]
        self._smask = sl["mask"]
        self._obs_dim = int(self.observation_builder.size)

    # ------------------------------------------------------------------ env plumbing
    @property
    def core(self) -> ConsensusCore | None:
        """The attached core (:meth:`attach`) or else the env's ``core`` (privileged)."""
        if self._core is not None:
            return self._core
        return getattr(self._env, "core", None)

    def attach(self, core: ConsensusCore) -> None:
        """Bind to ``core`` for a run (``simulate`` calls this, and :meth:`detach` after): the
        controller then uses ``core.dt`` as its step and ``core.batch_size`` copies."""
        if core.graph != self.graph:
            raise InvalidParameterError(
                f"core: its graph {core.graph!r} differs from the controller's scenario graph {self.graph!r}"
            )
        self._core = core
        self.dt = float(core.dt)

    def detach(self) -> None:
        """Undo :meth:`attach` (``simulate`` calls it after the run): back to the env's core and ``dt``."""
        self._core = None
        self.dt = self._env_dt

    # ------------------------------------------------------------------ protocol
    def reset(self) -> None:
        """Start a new episode: forget the batch size and any internal state."""
        self.batch_size = None

    def act(self, observations: dict[str, NDArray[Any]]) -> dict[str, NDArray[np.float32]]:
        """Actions ``agent -> array (1,) float32`` in ``[-1, 1]`` for the PettingZoo dicts.

        ``observations`` must hold every agent ``agent_0..agent_{n-1}`` (the env's agents all
        live and end together), or be empty (returns ``{}``).
        """
        if not observations:
            return {}
        names = agent_names(self.n)
        if set(observations) != set(names):
            raise InvalidParameterError(
                f"observations: need exactly the agents {names[0]}..{names[-1]}; "
                f"got {sorted(observations)}"
            )
        obs = np.stack([np.asarray(observations[a], dtype=np.float64).reshape(-1) for a in names])
        actions, _ = self.predict(obs)
        return {a: actions[i].astype(np.float32) for i, a in enumerate(names)}

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float64], Any]:
        """SB3-style batched call: ``observation (rows, obs_dim)``, ``rows = B * n``.

        ``episode_start (rows,)`` (bool) restarts the internal state of the flagged rows first.
        Returns ``actions (rows, 1)`` in ``[-1, 1]`` and ``state`` unchanged (``None``).
        ``deterministic`` is accepted for compatibility; every controller here is deterministic.
        """
        obs = np.asarray(observation)
        if obs.dtype != np.float32:  # float32 (the envs' observations) is read as it is, by _actions
            obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self._obs_dim or obs.shape[0] % self.n:
            raise InvalidParameterError(
                f"observation: must have shape (B * {self.n}, {self._obs_dim}) (rows = agents), "
                f"got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise InvalidParameterError("observation: contains NaN or inf")
        b = obs.shape[0] // self.n
        if self.batch_size is None or (b != self.batch_size and not self.stateful):
            self.batch_size = b
            self._init_state(b)
        elif b != self.batch_size:
            raise InvalidParameterError(
                f"observation: {obs.shape[0]} rows = {b} copies of {self.n} agents, but this episode "
                f"started with {self.batch_size}; call reset() first"
            )
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (obs.shape[0],):
                raise InvalidParameterError(
                    f"episode_start: must have one flag per row ({obs.shape[0]},), got {starts.shape}"
                )
            if starts.any():
                self._reset_rows(starts.reshape(b, self.n))
        return self._actions(obs.reshape(b, self.n, self._obs_dim)), state

    def _actions(self, obs: NDArray[Any]) -> NDArray[np.float64]:
        """``(B n, 1)`` normalised actions from validated observations ``(B, n, obs_dim)`` (float32
        or float64; computed in float64): :meth:`_advance` (the state update from the step-start
        sample), then :meth:`_control`."""
        obs = obs.astype(np.float64, copy=False)
        self._advance(obs)
        u = self._control(obs)  # (B, n) physical
        return np.clip(u / self.u_max, -1.0, 1.0).reshape(-1, 1)

    # ------------------------------------------------------------------ hooks
    def _init_state(self, batch_size: int) -> None:
        """Allocate internal state for ``batch_size`` copies (called on the first predict)."""

    def _reset_rows(self, rows: NDArray[np.bool_]) -> None:
        """Restart the internal state of agents ``rows (B, n)``."""

    def _advance(self, obs: FloatArray) -> None:
        """Advance the internal state by ``dt`` from the step-start observations; called
        before :meth:`_control` of the same step."""

    def _control(self, obs: FloatArray) -> FloatArray:  # pragma: no cover - abstract
        raise NotImplementedError

    def estimates(self) -> dict[str, FloatArray]:
        """Internal estimates to record (name -> ``(B, ...)``); none by default."""
        return {}

    # ------------------------------------------------------------------ helpers
    def _split(self, obs: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``x_i (B, n)``, ``e_i (B, n)``, ``x_nbr (B, n, D)``, ``mask (B, n, D)`` from the
        observation rows: only agent ``i``'s own row is used for agent ``i``."""
        return (obs[:, :, self._ix], obs[:, :, self._ie], obs[:, :, self._sx_nbr],
                obs[:, :, self._smask])
