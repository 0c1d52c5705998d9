"""The normalised score and the tuned baselines' shipped parameters.

``S = (J_zero - J_pi) / (J_zero - J_tuned)`` on a task's test seeds, ``J`` the mean primary metric
over those seeds: ``0`` is zero input, ``1`` the tuned paper controller (``adaptive-tuned``),
``> 1`` beats it. The privileged oracle is reported beside it as a reference, never as ``1``.

The tuned parameters (``consensus-tune``) ship as package data, ``tuned.json``::

    {"<task id>": {"adaptive-tuned": {"k": ..., "gamma": ...}, "fixed-gain-tuned": {"k": ...},
                   "_tuning": {"sampler": ..., "trials": ..., "seeds": ..., "objective": ...}}}
"""

from __future__ import annotations

import json
from functools import cache
from importlib import resources
from typing import Any

import numpy as np

from consensus_env.errors import InvalidParameterError

TUNED_FILE = "tuned.json"
TUNED_POLICIES: tuple[str, ...] = ("adaptive-tuned", "fixed-gain-tuned")


def normalised_score(j_policy: Any, j_zero: float, j_tuned: float) -> Any:
    """``(j_zero - j_policy) / (j_zero - j_tuned)`` (elementwise for an array ``j_policy``)."""
    denom = float(j_zero) - float(j_tuned)
    if not np.isfinite(denom) or denom <= 0:
        raise InvalidParameterError(f"j_tuned: the tuned baseline must beat zero input (J_zero={j_zero:g}, "
                                    f"J_tuned={j_tuned:g})")
    return (float(j_zero) - np.asarray(j_policy, dtype=np.float64)) / denom


@cache
def _tuned_table() -> dict[str, Any]:
    text = resources.files("consensus_env.benchmark").joinpath(TUNED_FILE).read_text(encoding="utf-8")
    table: dict[str, Any] = json.loads(text)
    return table


def tuned_parameters(task_id: str, policy: str) -> dict[str, Any]:
    """The shipped tuned parameters of ``policy`` (one of :data:`TUNED_POLICIES`) on a task."""
    if policy not in TUNED_POLICIES:
        raise InvalidParameterError(f"policy: must be one of {list(TUNED_POLICIES)}, got {policy!r}")
    entry = _tuned_table().get(task_id)
    if entry is None or policy not in entry:
        raise InvalidParameterError(f"{policy}: no tuned parameters for task {task_id!r} in {TUNED_FILE}; "
                                    f"run consensus-tune --task {task_id}")
    params: dict[str, Any] = dict(entry[policy])
    return params
