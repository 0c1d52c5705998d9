"""The native learner's policies in the safe policy format, and the controllers that run them.

:func:`export_policy` turns a learner's actor (and observation statistics) into a
:class:`~consensus_env.policies.SavedPolicy`: the network's weights under the format's names,
the observation layout it reads, the task, the interface (``"learner"`` or ``"residual"``) and
the origin. :func:`training.policies.bind_factory` runs a saved policy on a task.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from consensus_env.benchmark import Task
from consensus_env.policies import NetworkSpec, ObservationSpec, PolicySpec, SavedPolicy, library_versions
from consensus_env.scenarios import Scenario
from training.native.config import PPOConfig
from training.native.learner import PPOLearner

FRAMEWORK = "native"
#: The base controller of the residual interface (:mod:`baselines.tuned`).
RESIDUAL_BASE = "adaptive-tuned"


def algo_name(config: PPOConfig) -> str:
    """``"ppo"`` or ``"ppo-gru"`` (the origin's ``algo``; the interface is the spec's own field)."""
    return "ppo" if config.recurrent == "none" else f"ppo-{config.recurrent}"


def scenario_options(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Plain-JSON env options of a run without a task (a scenario object by its name); the spec
    adds the training env's ``dt`` and ``max_cycles``."""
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
    env = learner.env
    builder = env.observation_builder
    scale_free = bool(builder.scale_free)
    gain = float(task.action_gain if task is not None else env.engine.options.action_gain)
    network = NetworkSpec(pre=tuple(c.hidden), cell=None if c.recurrent == "none" else c.recurrent,
                          cell_size=c.gru_size if c.recurrent != "none" else 0, post=(),
                          activation=c.activation, squash="clip")
    observation = ObservationSpec(size=learner.obs_size, max_degree=learner.max_degree,
                                  prev_action=builder.prev_action, time_feature=builder.time_feature,
                                  scale_free=scale_free, action_gain=gain if scale_free else 0.0,
                                  extras=learner.extras)
    spec = PolicySpec(network=network, observation=observation, task=None if task is None else task.id,
                      definition_hash=None if task is None else task.definition_hash(),
                      scenario=None if env_kwargs is None else {**scenario_options(env_kwargs),
                                                                "dt": env.engine.dt,
                                                                "max_cycles": env.engine.max_cycles},
                      interface="residual" if c.residual else "learner",
                      residual={"base": RESIDUAL_BASE, "bound": c.residual_bound} if c.residual else None,
                      normalizer=learner.obs_norm.spec(),
                      origin={"framework": FRAMEWORK, "algo": algo_name(c), "seed": int(seed),
                              "agent_steps": int(agent_steps)},
                      versions=library_versions("torch"))
    return SavedPolicy(spec, {**learner.actor.net.arrays(), **learner.obs_norm.weights()})
