""":class:`BoundPolicy`: a saved policy bound to an env, acting as a controller (``reset`` / ``predict``).

Binding (:meth:`SavedPolicy.bind <consensus_env.policies.SavedPolicy.bind>`) compares what the env
shows with what the policy was trained on and refuses, in one line naming the first difference
(:class:`InvalidParameterError`), any of:

* another interface (``"learner"`` / ``"residual"``, the env's ``interface``, default learner),
  or another residual base;
* another task, or the same task id with another definition hash, when ``task=`` is given;
* ``scale_free``, or (scale-free) the action gain ``kappa``;
* a graph of larger maximum degree than the policy's neighbour slots (a smaller one is re-padded,
  :mod:`consensus_env.policies.layout`);
* ``prev_action`` or ``time_feature`` present on one side only (the env computes them: nothing is
  reconstructed here), an interface feature (``extras``) the env's ``obs_slices`` lack;
* a centralised policy on another number of agents.

A policy trained at another ``dt`` (its ``scenario["dt"]``) is bound with a ``UserWarning``.

The env is any env-like object exposing ``observation_builder`` (a
:class:`~consensus_env.observations.LocalObservation`, whose ``scale_free``, ``max_degree``,
``prev_action`` and ``time_feature`` are the env's), ``scenario``, ``dt`` and, when scale-free, its
action gain (``action_gain``, or ``options.action_gain`` of the env or of its ``engine`` /
``_engine``); optionally ``obs_slices`` / ``obs_size`` (the observation it hands over, when wider
than the builder's).

Acting: ``predict(obs (rows, S), state=None, episode_start=None)`` re-lays each row to the
policy's frame, stacks the last ``frame_stack`` frames oldest first (frames before the episode's
first read as zeros after the normaliser, as SB3's ``VecFrameStack`` after ``VecNormalize``),
runs the network (:meth:`SavedPolicy.forward`) with its recurrent state kept inside (zeros at the
rows' episode starts; a ``state`` passed in replaces it first) and returns ``(actions (rows, 1)
in [-1, 1], state)``. Rows are agents, row ``b n + i`` agent ``i`` of copy ``b``; a centralised
policy needs whole copies.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.policies.layout import frame_index, take_frame
from consensus_env.policies.network import FloatArray, State
from consensus_env.policies.spec import ObservationSpec, PolicySpec

if TYPE_CHECKING:
    from consensus_env.policies.saved import SavedPolicy


def env_action_gain(env: Any) -> float | None:
    """The env's action gain ``kappa`` (its own ``action_gain`` or ``options.action_gain``, or its
    engine's), or ``None`` if it exposes none."""
    for obj in (env, getattr(env, "engine", None), getattr(env, "_engine", None)):
        if obj is None:
            continue
        for holder in (obj, getattr(obj, "options", None)):
            gain = getattr(holder, "action_gain", None)
            if isinstance(gain, (int, float)) and not isinstance(gain, bool):
                return float(gain)
    return None


def env_observation_spec(env: Any, *, max_degree: int | None = None, frame_stack: int = 1,
                         joint_agents: int = 0, extras: tuple[str, ...] = ()) -> ObservationSpec:
    """The :class:`ObservationSpec` of a policy that reads ``env``'s observations (its builder's
    features, its scale-free setting and action gain), re-padded to ``max_degree`` slots (default:
    the env's) and stacked ``frame_stack`` deep; binding such a policy to ``env`` succeeds."""
    builder = getattr(env, "observation_builder", env)
    if not isinstance(builder, LocalObservation):
        raise InvalidParameterError(f"env: must expose observation_builder (a LocalObservation), got "
                                    f"{type(env).__name__}")
    d = builder.max_degree if max_degree is None else int(max_degree)
    gain = env_action_gain(env) if builder.scale_free else 0.0
    if gain is None:
        raise InvalidParameterError("env: scale-free observations, but the env exposes no action_gain")
    frame = 3 + 3 * d + int(builder.prev_action) + int(builder.time_feature) + len(extras)
    return ObservationSpec(size=frame * frame_stack * max(joint_agents, 1), max_degree=d,
                           prev_action=builder.prev_action, time_feature=builder.time_feature,
                           scale_free=builder.scale_free, action_gain=gain, frame_stack=frame_stack,
                           extras=tuple(extras), joint_agents=joint_agents)


def _differs(what: str, trained: Any, env: Any, hint: str = "") -> InvalidParameterError:
    return InvalidParameterError(f"policy: trained with {what}={trained!r}, the env has {what}={env!r}{hint}")


def check_binding(spec: PolicySpec, env: Any, builder: LocalObservation, slices: dict[str, slice],
                  task: Any = None) -> None:
    """Raise :class:`InvalidParameterError` naming the first difference between ``spec`` and the env
    (module docstring); return ``None`` when the policy can act on it."""
    o = spec.observation
    interface = getattr(env, "interface", "learner")
    if interface != spec.interface:
        raise _differs("interface", spec.interface, interface)
    if spec.interface == "residual":
        residual = getattr(env, "residual", None)
        if residual is not None and dict(residual) != spec.residual:
            raise _differs("residual", spec.residual, dict(residual))
    if task is not None and spec.task is not None:
        task_id, task_hash = str(task.id), str(task.definition_hash())
        if task_id != spec.task:
            raise InvalidParameterError(f"policy: trained on task {spec.task}, the evaluation is on task "
                                        f"{task_id}")
        if spec.definition_hash is not None and task_hash != spec.definition_hash:
            raise InvalidParameterError(
                f"policy: trained on {spec.task} with definition hash {spec.definition_hash}, this {task_id} "
                f"has definition hash {task_hash} (another definition of the task)")
    hint = f" (a policy of task {spec.task}: evaluate it with --task {spec.task})" if spec.task else ""
    if builder.scale_free != o.scale_free:
        raise _differs("scale_free", o.scale_free, builder.scale_free, hint)
    if o.scale_free:
        gain = env_action_gain(env)
        if gain is None:
            raise InvalidParameterError("env: scale-free observations, but the env exposes no action_gain "
                                        "(options.action_gain) to check the policy's against")
        if not math.isclose(gain, o.action_gain, rel_tol=1e-12, abs_tol=0.0):
            raise _differs("action_gain", o.action_gain, gain, hint)
    if builder.max_degree > o.max_degree:
        frame_index(slices, builder.max_degree, o.max_degree)  # (raises, naming both degrees)
    if builder.prev_action != o.prev_action:
        raise _differs("prev_action", o.prev_action, builder.prev_action, hint)
    if builder.time_feature != o.time_feature:
        raise _differs("time_feature", o.time_feature, builder.time_feature, hint)
    n = int(env.scenario.n_agents)
    if o.joint_agents and o.joint_agents != n:
        raise InvalidParameterError(f"policy: a centralised policy of {o.joint_agents} agents, the env has "
                                    f"{n} agents")
    for name in o.extras:
        if name not in slices:
            raise InvalidParameterError(f"policy: reads the interface feature {name!r}, the env's "
                                        f"observations lack it (its features: {sorted(slices)})")
    trained_dt = (spec.scenario or {}).get("dt")
    env_dt = getattr(env, "dt", None)
    if isinstance(trained_dt, (int, float)) and isinstance(env_dt, (int, float)) and abs(
            float(trained_dt) - float(env_dt)) > 1e-12 * max(1.0, abs(float(env_dt))):
        warnings.warn(f"policy: trained at dt={trained_dt} s, acting at dt={env_dt} s", UserWarning,
                      stacklevel=4)


class BoundPolicy:
    """A :class:`~consensus_env.policies.SavedPolicy` acting on one env's observations (module
    docstring). Built by :meth:`SavedPolicy.bind`.

    Attributes:
        saved, spec: the policy. observation_builder: the env's (the layout ``predict`` reads;
        ``simulate_batch`` builds its engine with the same optional features). scenario: the env's.
    """

    def __init__(self, saved: SavedPolicy, env: Any, *, task: Any = None) -> None:
        builder = getattr(env, "observation_builder", None)
        if not isinstance(builder, LocalObservation) or not hasattr(env, "scenario"):
            raise InvalidParameterError(
                f"env: must expose observation_builder (a LocalObservation) and scenario, got "
                f"{type(env).__name__}")
        spec = saved.spec
        slices = dict(getattr(env, "obs_slices", None) or builder.slices)
        check_binding(spec, env, builder, slices, task)
        o = spec.observation
        self.saved = saved
        self.spec = spec
        self.observation_builder = builder
        self.scenario = env.scenario
        self.n = int(env.scenario.n_agents)
        self.possible_agents = [f"agent_{i}" for i in range(self.n)]
        features = [*(["prev_u"] if o.prev_action else []), *(["time"] if o.time_feature else []), *o.extras]
        self._index = frame_index(slices, builder.max_degree, o.max_degree, features)
        self._widths = sorted({int(builder.size), int(getattr(env, "obs_size", builder.size))})
        self._widths = [w for w in self._widths if w > int(self._index.max())]
        unit = o.actions * o.frame_size  # one frame of a network row
        if spec.normalizer is not None:  # raw values that normalise to exactly 0
            self._blank = np.asarray(saved.weights["obs_mean"], dtype=np.float64).reshape(o.frame_stack, unit)
        else:
            self._blank = np.zeros((o.frame_stack, unit))
        self._units = -1
        self._stack = np.zeros((0, o.frame_stack, unit))  # raw frames, oldest first
        self._filled = np.zeros((0, o.frame_stack), dtype=bool)  # slots holding a frame of this episode
        self._state: State = None

    def __repr__(self) -> str:
        return f"BoundPolicy({self.saved!r}, scenario={self.scenario.name!r})"

    def reset(self) -> None:
        """Forget everything: the next ``predict`` starts every row's episode."""
        self._units = -1

    def _alloc(self, units: int) -> None:
        self._units = units
        self._stack = np.broadcast_to(self._blank, (units, *self._blank.shape)).copy()
        self._filled = np.zeros((units, self._blank.shape[0]), dtype=bool)
        self._state = self.saved.initial_state(units)

    def _restart(self, units: NDArray[np.bool_]) -> None:
        self._stack[units] = self._blank
        self._filled[units] = False
        st = self._state
        if st is None:
            return
        if isinstance(st, tuple):
            h, c = st[0].copy(), st[1].copy()
            h[units] = 0.0
            c[units] = 0.0
            self._state = (h, c)
        else:
            h = st.copy()
            h[units] = 0.0
            self._state = h

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[FloatArray, State]:
        """Actions ``(rows, 1)`` in ``[-1, 1]`` for observations ``(rows, S)`` (module docstring).

        Raises:
            InvalidParameterError: observations of another width or not finite, ``episode_start``
                not one flag per row, ``deterministic=False`` (a saved policy has no noise model).
        """
        if not deterministic:
            raise InvalidParameterError("deterministic: a saved policy acts with its mean action; "
                                        "deterministic=False is not available")
        obs = np.asarray(observation, dtype=np.float64)
        if obs.ndim == 1:
            obs = obs[None]
        if obs.ndim != 2 or obs.shape[1] not in self._widths:
            raise InvalidParameterError(f"observation: must have shape (rows, {self._widths[0]}) (the env's "
                                        f"observation_builder layout), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise InvalidParameterError("observation: contains NaN or inf")
        rows = obs.shape[0]
        joint = self.spec.observation.joint_agents
        if joint and rows % self.n:
            raise InvalidParameterError(f"observation: a centralised policy needs whole copies of all "
                                        f"{self.n} agents, got {rows} rows")
        units = rows // self.n if joint else rows
        if units != self._units:
            self._alloc(units)
        if state is not None:
            self._state = self.saved._check_state(state, units)
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (rows,):
                raise InvalidParameterError(f"episode_start: must have one flag per row ({rows},), "
                                            f"got {starts.shape}")
            unit_starts = np.asarray(starts.reshape(units, self.n).any(axis=1) if joint else starts)
            if unit_starts.any():
                self._restart(unit_starts)
        frame = take_frame(obs, self._index)
        if joint:
            frame = frame.reshape(units, -1)
        stack, filled = self._stack, self._filled
        stack[:, :-1] = stack[:, 1:]
        filled[:, :-1] = filled[:, 1:]
        stack[:, -1] = frame
        filled[:, -1] = True
        if not filled[:, 0].all():  # slots before the episode's first frame: the blank of their slot
            empty = ~filled
            stack[empty] = np.broadcast_to(self._blank, stack.shape)[empty]
        action, self._state = self.saved._run(stack.reshape(units, -1), self._state)
        return action.reshape(rows, 1), self._state

    def act(self, observations: dict[str, Any]) -> dict[str, NDArray[np.float32]]:
        """PettingZoo dicts ``agent -> obs (S,)`` of every agent -> ``agent -> action (1,)`` float32."""
        if not observations:
            return {}
        if set(observations) != set(self.possible_agents):
            raise InvalidParameterError(f"observations: need exactly the agents agent_0..agent_{self.n - 1}; "
                                        f"got {sorted(observations)}")
        stacked = np.stack([np.asarray(observations[a], dtype=np.float64).reshape(-1)
                            for a in self.possible_agents])
        actions, _ = self.predict(stacked)
        return {a: actions[i].astype(np.float32) for i, a in enumerate(self.possible_agents)}
