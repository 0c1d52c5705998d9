"""The normalised score ``S`` of saved policies on a task's seeds, the references computed once.

:func:`task_scorer` returns ``evaluate(policy) -> S``, ``S = (J_zero - J) / (J_zero - J_tuned)``
(:func:`consensus_env.benchmark.normalised_score`) over the first ``count`` seeds of ``split``,
``J`` the mean primary metric of :func:`consensus_env.benchmark.run_episodes` (paired seeds);
``J_zero`` and ``J_adaptive-tuned`` are run once, when the scorer is made: what a learning curve
calls at every point.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task, normalised_score, run_episodes
from consensus_env.policies import SavedPolicy
from training.native.policy import policy_controller
from training.task_runs import REFERENCE


def references(task: Task, seeds: list[int]) -> tuple[float, float]:
    """``(J_zero, J_adaptive-tuned)`` on ``seeds``."""
    kw = task.make_env_kwargs("controller")
    j_zero = float(np.mean(run_episodes(kw, None, seeds).primary))
    j_tuned = float(np.mean(run_episodes(kw, baseline_factory(REFERENCE, task), seeds).primary))
    return j_zero, j_tuned


def mean_j(policy: SavedPolicy, task: Task, seeds: list[int]) -> float:
    """The mean primary metric ``J`` of ``policy`` on ``seeds`` (deterministic actions)."""
    factory, interface = policy_controller(policy, task)
    return float(np.mean(run_episodes(task.make_env_kwargs(interface), factory, seeds).primary))


def task_scorer(task: Task, *, split: str = "validation", count: int | None = 32
                ) -> Callable[[SavedPolicy], float]:
    """``evaluate(policy) -> S`` on the first ``count`` seeds of ``split`` (module docstring)."""
    seeds = task.seeds(split, count)
    j_zero, j_tuned = references(task, seeds)

    def evaluate(policy: SavedPolicy) -> float:
        return float(normalised_score(mean_j(policy, task, seeds), j_zero, j_tuned))
    return evaluate
