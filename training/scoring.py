"""The normalised score ``S`` of policies on a task's seeds, the references computed once.

:class:`TaskScorer` runs ``zero`` and ``adaptive-tuned`` once, when it is made, on the first
``count`` seeds of ``split``; then ``scorer(policy)`` (a saved policy) or
``scorer.score(factory, interface)`` (any policy factory of :func:`consensus_env.benchmark.run_episodes`)
is ``S = (J_zero - J) / (J_zero - J_adaptive-tuned)`` (:func:`consensus_env.benchmark.normalised_score`),
``J`` the mean primary metric over those seeds (paired): what a learning curve calls at every point.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task, normalised_score, run_episodes
from consensus_env.benchmark.rollout import PolicyFactory
from consensus_env.policies import SavedPolicy
from training.policies import bind_factory

REFERENCE = "adaptive-tuned"
FLOOR = "zero"


def mean_j(task: Task, factory: PolicyFactory | None, interface: str, seeds: list[int]) -> float:
    """The mean primary metric ``J`` of ``factory``'s policy on ``seeds`` of ``task``'s ``interface``."""
    return float(np.mean(run_episodes(task.make_env_kwargs(interface), factory, seeds).primary))


def policy_j(policy: SavedPolicy, task: Task, seeds: list[int]) -> float:
    """The mean ``J`` of a saved policy (deterministic actions) on ``seeds``."""
    return mean_j(task, *bind_factory(policy, task), seeds)


class TaskScorer:
    """``S`` on the first ``count`` seeds of ``split`` (module docstring); ``j_zero`` and ``j_tuned``,
    when given, are those references already computed on the same seeds (a benchmark's baselines)."""

    def __init__(self, task: Task, *, split: str = "validation", count: int | None = 32,
                 j_zero: float | None = None, j_tuned: float | None = None) -> None:
        self.task = task
        self.seeds = task.seeds(split, count)
        self.j_zero = mean_j(task, None, "controller", self.seeds) if j_zero is None else float(j_zero)
        self.j_tuned = (mean_j(task, baseline_factory(REFERENCE, task), "controller", self.seeds)
                        if j_tuned is None else float(j_tuned))

    def score(self, factory: Any, interface: str = "learner") -> float:
        """``S`` of the policy ``factory(env)`` acting on ``interface``."""
        j = mean_j(self.task, factory, interface, self.seeds)
        return float(normalised_score(j, self.j_zero, self.j_tuned))

    def __call__(self, policy: SavedPolicy) -> float:
        """``S`` of a saved policy."""
        return self.score(*bind_factory(policy, self.task))
