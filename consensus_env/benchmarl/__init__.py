"""A BenchMARL task family: the consensus tasks as BenchMARL tasks, trained with no user code.

* :func:`list_tasks`, :func:`task_config` (:mod:`consensus_env.benchmarl.tasks`): the shipped
  tasks, one YAML file each in ``conf/`` (the env keywords of the task), and the hook through
  which the versioned benchmark tasks join them.
* :func:`make_task` / :class:`ConsensusTaskClass` (:mod:`consensus_env.benchmarl.task`): the
  BenchMARL ``TaskClass`` over the native batched TorchRL env.
* ``python -m consensus_env.benchmarl --algorithm mappo --task time-varying --seed 0``
  (:mod:`consensus_env.benchmarl.run`): one experiment, IPPO, MAPPO, MASAC, MADDPG, IDDPG or ISAC.
* ``--sb3-ppo`` (:mod:`consensus_env.benchmarl.sb3_ppo`): IPPO and MAPPO with SB3 PPO's
  advantage normalisation, orthogonal initialisation and state-independent log-std Gaussian.
* ``consensus-eval --policy benchmarl:PATH`` (:mod:`consensus_env.benchmarl.policy`): a trained
  experiment as a policy of the evaluation.

Importing this package imports neither torch nor BenchMARL (the ``benchmarl`` extra).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from consensus_env.benchmarl.tasks import list_tasks, task_config

if TYPE_CHECKING:
    from consensus_env.benchmarl.task import ConsensusTaskClass, make_task

__all__ = ["ConsensusTaskClass", "list_tasks", "make_task", "task_config"]


def __getattr__(name: str) -> Any:
    if name in ("ConsensusTaskClass", "make_task"):
        from consensus_env.benchmarl import task

        return getattr(task, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
