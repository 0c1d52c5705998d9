"""A BenchMARL task family: the benchmark tasks as BenchMARL tasks, trained with no user code.

* :func:`list_tasks`, :func:`task_config` (:mod:`consensus_env.benchmarl.tasks`): the shipped
  tasks, one YAML file per benchmark task in ``conf/`` (``benchmark: Ring10-v1``), whose env
  keywords are the task's.
* :func:`make_task` / :class:`ConsensusTaskClass` (:mod:`consensus_env.benchmarl.task`): the
  BenchMARL ``TaskClass`` over the native batched TorchRL env.

The trainer is not part of the library: ``python -m training.benchmarl --algorithm mappo --task
Ring10-v1`` (:mod:`training.benchmarl`) runs one experiment, with its SB3-PPO variant and the
exporter into the safe policy format. Importing this package imports neither torch nor BenchMARL
(the ``benchmarl`` extra).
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
