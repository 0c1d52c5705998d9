"""The task family's configurations: one YAML file per task in ``conf/`` (package data).

A task's configuration is the keyword arguments of
:class:`~consensus_env.wrappers.torchrl.ConsensusTorchEnv` (``scenario``, ``dt``,
``max_cycles``, any environment option and scenario override). :func:`task_config` reads a
shipped YAML file; :func:`benchmark_task_config` is the one place where the versioned benchmark
tasks (:mod:`consensus_env.benchmark`, ``get_task(name)``) become configurations of the same
kind, so that every benchmark task is a BenchMARL task too.

This module imports neither torch nor BenchMARL (PyYAML only when a file is read).
"""

from __future__ import annotations

import importlib.resources
from typing import Any

from consensus_env.errors import InvalidParameterError

CONF_PACKAGE = "consensus_env.benchmarl"
CONF_DIR = "conf"


def list_tasks() -> list[str]:
    """Names of the shipped tasks (the YAML files in ``conf/``), sorted."""
    root = importlib.resources.files(CONF_PACKAGE) / CONF_DIR
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def task_config(name: str) -> dict[str, Any]:
    """The environment keywords of task ``name``: a shipped YAML task, else a benchmark task.

    Raises:
        InvalidParameterError: no task has that name (the message lists the known ones).
    """
    if name in list_tasks():
        import yaml

        text = (importlib.resources.files(CONF_PACKAGE) / CONF_DIR / f"{name}.yaml").read_text()
        config = yaml.safe_load(text)
        if not isinstance(config, dict) or "scenario" not in config:
            raise InvalidParameterError(f"task: {name}.yaml must be a mapping with a 'scenario' key")
        return config
    try:
        return benchmark_task_config(name)
    except (ImportError, KeyError, InvalidParameterError):
        pass
    raise InvalidParameterError(f"task: unknown {name!r}; known: {', '.join(list_tasks())}")


def benchmark_task_config(name: str) -> dict[str, Any]:
    """The environment keywords of the versioned benchmark task ``name``
    (``consensus_env.benchmark.get_task(name).make_env_kwargs()``: the scenario object with the
    task's overrides, ``dt``, ``max_cycles`` and observation options).

    Raises:
        ImportError: this installation has no :mod:`consensus_env.benchmark`.
    """
    from consensus_env.benchmark import get_task  # type: ignore[import-not-found,unused-ignore]

    return dict(get_task(name).make_env_kwargs())
