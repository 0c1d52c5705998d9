"""The task family's configurations: one YAML file per task in ``conf/`` (package data).

A task's configuration is the keyword arguments of
:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv` (``scenario``, ``dt``,
``max_cycles``, any environment option and scenario override). Two kinds of YAML file:

* a ``scenario`` key: the file holds the keywords (``time-varying.yaml``);
* a ``benchmark`` key: a task of the versioned benchmark (:mod:`consensus_env.benchmark`),
  whose keywords are ``get_task(name).make_env_kwargs("learner")`` (the task's instances,
  observations, actions, reward and integrator), updated with the file's other keys. Every v1
  task has one (``Ring10-v1.yaml`` ...).

:func:`task_config` also takes a benchmark task id that has no file (case-insensitive, as
:func:`consensus_env.benchmark.get_task`).

This module imports neither torch nor BenchMARL (PyYAML only when a file is read).
"""

from __future__ import annotations

import importlib.resources
from typing import Any

from consensus_env.benchmark import get_task
from consensus_env.errors import InvalidParameterError

CONF_PACKAGE = "consensus_env.benchmarl"
CONF_DIR = "conf"
#: The YAML key that names a benchmark task (:func:`benchmark_task_config`).
BENCHMARK_KEY = "benchmark"


def list_tasks() -> list[str]:
    """Names of the shipped tasks (the YAML files in ``conf/``), sorted."""
    root = importlib.resources.files(CONF_PACKAGE) / CONF_DIR
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def task_config(name: str) -> dict[str, Any]:
    """The environment keywords of task ``name``: a shipped YAML task, else a benchmark task.

    Raises:
        InvalidParameterError: no task has that name (the message lists the known ones), or its
            file is not a mapping with a ``scenario`` or a ``benchmark`` key.
    """
    if name in list_tasks():
        import yaml

        text = (importlib.resources.files(CONF_PACKAGE) / CONF_DIR / f"{name}.yaml").read_text()
        config = yaml.safe_load(text)
        if not isinstance(config, dict) or ("scenario" in config) == (BENCHMARK_KEY in config):
            raise InvalidParameterError(f"task: {name}.yaml must be a mapping with a 'scenario' or a "
                                        f"'{BENCHMARK_KEY}' key")
        if BENCHMARK_KEY in config:
            overrides = dict(config)
            return {**benchmark_task_config(str(overrides.pop(BENCHMARK_KEY))), **overrides}
        return config
    try:
        return benchmark_task_config(name)
    except InvalidParameterError:
        pass
    raise InvalidParameterError(f"task: unknown {name!r}; known: {', '.join(list_tasks())}")


def benchmark_task_config(name: str) -> dict[str, Any]:
    """The environment keywords of the versioned benchmark task ``name``:
    ``consensus_env.benchmark.get_task(name).make_env_kwargs("learner")`` (the task's scenario
    object with its instance transform, ``dt``, ``max_cycles``, reward, integrator and the
    learner's observation and action options).

    Raises:
        InvalidParameterError: no benchmark task has that name.
    """
    return dict(get_task(name).make_env_kwargs("learner"))
