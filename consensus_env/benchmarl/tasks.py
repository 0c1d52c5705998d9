"""The task family's configurations: one YAML file per benchmark task in ``conf/`` (package data).

A file names a task of the versioned benchmark (:mod:`consensus_env.benchmark`) and nothing else
(``benchmark: Ring10-v1``); there is one for every task of every suite (v1, v2, generalisation).
A task's configuration is the keyword arguments of
:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv`,
``get_task(id).make_env_kwargs("learner")``: the task's instances, observations, actions, reward
and integrator. :func:`task_config` also takes a benchmark task id that has no file
(case-insensitive, as :func:`consensus_env.benchmark.get_task`).

This module imports neither torch nor BenchMARL (PyYAML only when a file is read).
"""

from __future__ import annotations

import importlib.resources
from typing import Any

from consensus_env.benchmark import get_task
from consensus_env.benchmark import list_tasks as benchmark_tasks
from consensus_env.errors import InvalidParameterError

CONF_PACKAGE = "consensus_env.benchmarl"
CONF_DIR = "conf"
#: The one key of a task's YAML file: the benchmark task id.
BENCHMARK_KEY = "benchmark"


def list_tasks() -> list[str]:
    """Names of the shipped tasks (the YAML files in ``conf/``: benchmark task ids), sorted."""
    root = importlib.resources.files(CONF_PACKAGE) / CONF_DIR
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def task_id(name: str) -> str:
    """The benchmark task id of task ``name``: its YAML file's, else a benchmark task's.

    Raises:
        InvalidParameterError: no task has that name (the message lists the known ones), or its file
            is not ``benchmark: ID`` alone.
    """
    if isinstance(name, str) and name in list_tasks():
        import yaml

        text = (importlib.resources.files(CONF_PACKAGE) / CONF_DIR / f"{name}.yaml").read_text()
        config = yaml.safe_load(text)
        if not isinstance(config, dict) or set(config) != {BENCHMARK_KEY}:
            raise InvalidParameterError(f"task: {name}.yaml must hold '{BENCHMARK_KEY}: <task id>' and "
                                        f"nothing else")
        return get_task(str(config[BENCHMARK_KEY])).id
    try:
        return get_task(name).id
    except InvalidParameterError:
        pass
    raise InvalidParameterError(f"task: unknown {name!r}; known: {', '.join(benchmark_tasks())}")


def task_config(name: str) -> dict[str, Any]:
    """The environment keywords of task ``name`` (:func:`task_id`):
    ``consensus_env.benchmark.get_task(id).make_env_kwargs("learner")``."""
    return dict(get_task(task_id(name)).make_env_kwargs("learner"))
