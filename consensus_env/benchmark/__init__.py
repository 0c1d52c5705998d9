"""The consensus_env benchmark (v1): frozen tasks, the primary metric, the normalised score.

* :func:`list_tasks`, :func:`get_task` -> :class:`Task` (:mod:`consensus_env.benchmark.tasks`);
  ``task.make_env_kwargs()`` builds any env of the package for it; Gymnasium ids
  ``consensus_env/<Task>-v1``.
* :func:`run_episodes`: one episode per seed of a task under a policy, scored by the primary
  metric ``J`` (:func:`consensus_env.metrics.log_consensus_error`) and the secondary ones.
* :func:`normalised_score`: ``S = (J_zero - J) / (J_zero - J_tuned)``.
* :mod:`consensus_env.benchmark.aggregate`: IQM, stratified-bootstrap intervals, probability of
  improvement and performance profiles over runs and tasks (Agarwal et al. 2021).
"""

from consensus_env.benchmark.instances import SYMMETRY_CASES, TaskScenario
from consensus_env.benchmark.rollout import EpisodeScores, run_episodes
from consensus_env.benchmark.score import normalised_score, tuned_parameters
from consensus_env.benchmark.tasks import Task, get_task, list_tasks

__all__ = [
    "SYMMETRY_CASES",
    "EpisodeScores",
    "Task",
    "TaskScenario",
    "get_task",
    "list_tasks",
    "normalised_score",
    "run_episodes",
    "tuned_parameters",
]
