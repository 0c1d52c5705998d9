"""The consensus_env benchmark (v1, v2): frozen tasks and tracks, the primary metric, the normalised score.

* :func:`list_tasks`, :func:`get_task` -> :class:`Task` (:mod:`consensus_env.benchmark.tasks`);
  ``task.make_env_kwargs()`` builds any env of the package for it; Gymnasium ids
  ``consensus_env/<Task>-v<k>``; :data:`SUITES` the tasks each benchmark version reports (``v1``,
  ``v2``) and the generalisation tasks (``generalisation``: a :class:`TestCase` per test scenario).
* :func:`list_tracks`, :func:`get_track` -> :class:`Track` (:mod:`consensus_env.benchmark.tracks`):
  the budget tracks (sample efficiency at the v1 budget, 20x the budget) and their learning curves.
* :func:`run_episodes`: one episode per seed of a task under a policy, recorded by the package's one
  episode loop and scored (:func:`score`) by the primary metric ``J``
  (:func:`consensus_env.metrics.log_consensus_error`) and the secondary ones.
* :func:`normalised_score`: ``S = (J_zero - J) / (J_zero - J_tuned)``.
* :mod:`consensus_env.benchmark.aggregate`: IQM, stratified-bootstrap intervals, probability of
  improvement and performance profiles over runs and tasks (Agarwal et al. 2021).
"""

from consensus_env.benchmark.instances import SYMMETRY_CASES, TaskScenario
from consensus_env.benchmark.rollout import EpisodeScores, run_episodes, score
from consensus_env.benchmark.score import normalised_score, tuned_parameters
from consensus_env.benchmark.tasks import SUITES, Task, TestCase, get_task, list_tasks, select_tasks
from consensus_env.benchmark.tracks import Track, get_track, list_tracks

__all__ = [
    "SUITES",
    "SYMMETRY_CASES",
    "EpisodeScores",
    "Task",
    "TaskScenario",
    "TestCase",
    "Track",
    "get_task",
    "get_track",
    "list_tasks",
    "list_tracks",
    "normalised_score",
    "run_episodes",
    "score",
    "select_tasks",
    "tuned_parameters",
]
