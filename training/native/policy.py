"""The native learner's policies in the safe policy format, and controllers that run them.

:func:`export_policy` turns a learner's actor (and observation statistics) into a
:class:`~consensus_env.policies.SavedPolicy`: the network's weights under the format's names,
the observation layout it reads, the task, the interface (``"learner"`` or ``"residual"``) and
the origin. :func:`policy_controller` runs a saved policy on a task's seeds: bound to the
learner interface's env, or composed with the base controller on the controller interface
(:class:`~consensus_env.wrappers.residual.ResidualPolicy`) for a residual one.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task
from consensus_env.errors import InvalidParameterError
from consensus_env.scenarios import Scenario
from consensus_env.wrappers.residual import ResidualPolicy
from consensus_env.policies import NetworkSpec, ObservationSpec, PolicySpec, SavedPolicy
from training.native.config import PPOConfig
from training.native.learner import PPOLearner

FRAMEWORK = "native"
#: The base controller of the residual interface (``baselines.tuned``).
RESIDUAL_BASE = "adaptive-tuned"
VERSION_PACKAGES = ("consensus_env", "numpy", "torch")


def algo_name(config: PPOConfig) -> str:
    """``"ppo"`` or ``"ppo-gru"`` (the origin's ``algo``; the interface is the spec's own field)."""
    return "ppo" if config.recurrent == "none" else f"ppo-{config.recurrent}"


def library_versions() -> dict[str, str]:
    """The versions of the libraries a saved policy's numbers depend on."""
    out = {}
    for name in VERSION_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def scenario_options(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Plain-JSON env options of a run without a task (a scenario object by its name)."""
    out: dict[str, Any] = {}
    for key, value in env_kwargs.items():
        if isinstance(value, Scenario):
            value = value.name
        elif isinstance(value, (np.dtype, type)):
            value = np.dtype(value).name
        elif isinstance(value, tuple):
            value = list(value)
        out[key] = value
    return out


def export_policy(learner: PPOLearner, *, task: Task | None, env_kwargs: dict[str, Any] | None, seed: int,
                  agent_steps: int) -> SavedPolicy:
    """The learner's current policy (its actor and observation statistics) as a saved policy."""
    c = learner.config
    builder = learner.env.observation_builder
    residual = c.residual
    scale_free = bool(builder.scale_free)
    gain = float(task.action_gain if task is not None else learner.env.engine.options.action_gain)
    network = NetworkSpec(pre=tuple(c.hidden), cell=None if c.recurrent == "none" else c.recurrent,
                          cell_size=c.gru_size if c.recurrent != "none" else 0, post=(),
                          activation=c.activation, squash="clip")
    observation = ObservationSpec(size=learner.obs_size, max_degree=learner.max_degree,
                                  prev_action=builder.prev_action, time_feature=builder.time_feature,
                                  scale_free=scale_free, action_gain=gain if scale_free else 0.0,
                                  extras=tuple(learner.env.interface.extras) if residual else ())
    spec = PolicySpec(network=network, observation=observation, task=None if task is None else task.id,
                      definition_hash=None if task is None else task.definition_hash(),
                      scenario=None if env_kwargs is None else scenario_options(env_kwargs),
                      interface="residual" if residual else "learner",
                      residual={"base": RESIDUAL_BASE, "bound": c.residual_bound} if residual else None,
                      normalizer=learner.obs_norm.spec(),
                      origin={"framework": FRAMEWORK, "algo": algo_name(c), "seed": int(seed),
                              "agent_steps": int(agent_steps)},
                      versions=library_versions())
    return SavedPolicy(spec, {**learner.actor.net.arrays(), **learner.obs_norm.weights()})


class FeatureController:
    """A saved policy as a controller on observations already in its input layout (the residual
    features): ``predict(obs (rows, size), state, episode_start)`` -> ``clip(mean, -1, 1) (rows, 1)``,
    its recurrent state zeroed at episode starts."""

    def __init__(self, policy: SavedPolicy) -> None:
        self.policy = policy
        self._state: Any = None

    def reset(self) -> None:
        self._state = None

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float64], Any]:
        s = self._state
        if s is not None and episode_start is not None:
            s = np.where(np.asarray(episode_start, dtype=bool).reshape(-1, 1), 0.0, s)
        mean, self._state = self.policy.forward(np.asarray(observation), s)
        if self.policy.spec.network.squash == "tanh":
            return np.tanh(mean), state
        return np.clip(mean, -1.0, 1.0), state


def policy_controller(policy: SavedPolicy, task: Task) -> tuple[Callable[[Any], Any], str]:
    """``(factory, interface)``: ``factory(env)`` runs ``policy`` in an env of ``task``'s
    ``interface`` (``task.make_env_kwargs(interface)``)."""
    spec = policy.spec
    if spec.interface == "learner":
        return (lambda env: FeatureController(policy)), "learner"
    if spec.interface != "residual" or spec.residual is None:
        raise InvalidParameterError(f"policy: interface must be 'learner' or 'residual', "
                                    f"got {spec.interface!r}")
    base = baseline_factory(str(spec.residual["base"]), task)
    bound = float(spec.residual["bound"])
    obs = spec.observation

    def residual(env: Any) -> ResidualPolicy:
        return ResidualPolicy(env, base(env) if base is not None else None, FeatureController(policy),
                              bound=bound, action_gain=obs.action_gain, prev_action=obs.prev_action,
                              time_feature=obs.time_feature)
    return residual, "controller"
