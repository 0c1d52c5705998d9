"""Gymnasium registration of ``consensus_env/Consensus-v0`` and of the benchmark tasks
(``consensus_env/Ring10-v1``, ...: :func:`consensus_env.benchmark.list_tasks`), run on
``import consensus_env``.

Entry points are strings, so registering imports nothing heavy.

:data:`GYM_ID` ``"consensus_env:consensus_env/Consensus-v0"`` is the id to pass to
``gym.make`` / ``gym.make_vec`` / SB3's ``make_vec_env``: Gymnasium imports the module before the
``:`` and so registers the env in whatever process builds it. A fresh interpreter, a
``spawn`` or ``forkserver`` worker (SB3's ``SubprocVecEnv`` default,
``gymnasium.vector.AsyncVectorEnv(context="spawn")``) has not imported ``consensus_env``, and
there the bare :data:`ENV_ID` raises ``NamespaceNotFound`` (Gymnasium 1.x has no plugin entry
points that would import it). Both ids name the same registered env.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "consensus_env/Consensus-v0"
GYM_ID = f"consensus_env:{ENV_ID}"
ENTRY_POINT = "consensus_env.envs.gym_env:ConsensusGymEnv"
VECTOR_ENTRY_POINT = "consensus_env.envs.vector_env:ConsensusVectorEnv"
TASK_ENTRY_POINT = "consensus_env.benchmark.envs:make_gym_env"
TASK_VECTOR_ENTRY_POINT = "consensus_env.benchmark.envs:make_vector_env"


def register_envs() -> None:
    """Register :data:`ENV_ID` and every benchmark task's id (single and native vector entry
    points; a task's kwargs name it, its scenario is built on ``make``); idempotent."""
    from consensus_env.benchmark.tasks import TASKS

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT)
    for task in TASKS.values():
        if task.gym_id not in gymnasium.registry:
            gymnasium.register(id=task.gym_id, entry_point=TASK_ENTRY_POINT,
                               vector_entry_point=TASK_VECTOR_ENTRY_POINT, kwargs={"task": task.id})
