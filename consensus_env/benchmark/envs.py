"""Gymnasium entry points of the benchmark tasks: ``gym.make("consensus_env/Ring10-v1")`` and
``gym.make_vec("consensus_env/Ring10-v1", num_envs=B, vectorization_mode="vector_entry_point")``
build the task's env (its ``"learner"`` interface: :meth:`Task.make_env_kwargs`); keyword
arguments given to ``make`` override the task's (``obs_dtype``, ``render_mode``, ...), which makes
it another problem: results are the task's only with its own settings.
"""

from __future__ import annotations

from typing import Any

from consensus_env.benchmark.tasks import get_task
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv


def make_gym_env(task: str, **kwargs: Any) -> ConsensusGymEnv:
    """The task's :class:`~consensus_env.envs.gym_env.ConsensusGymEnv`."""
    return ConsensusGymEnv(**{**get_task(task).make_env_kwargs("learner"), **kwargs})


def make_vector_env(task: str, num_envs: int = 1, **kwargs: Any) -> ConsensusVectorEnv:
    """The task's :class:`~consensus_env.envs.vector_env.ConsensusVectorEnv` of ``num_envs`` rows."""
    return ConsensusVectorEnv(num_envs, **{**get_task(task).make_env_kwargs("learner"), **kwargs})
