"""What every exporter into the safe format shares (numpy only; framework tensors by duck typing).

The exporters themselves read a framework's trained actor: ``training.export`` (SB3, RLlib) and
:mod:`consensus_env.benchmarl.export` (BenchMARL). They build a
:class:`~consensus_env.policies.PolicySpec` with :func:`trained_on` and the arrays with
:func:`as_array`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from consensus_env.errors import InvalidParameterError


def as_array(value: Any) -> np.ndarray:
    """A tensor (anything with ``detach()``) or array as a float32/float64 numpy array."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value)
    return arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float32)


def activation_name(module: Any, where: str) -> str:
    """``"tanh"`` or ``"relu"`` of an activation module, class or name, else InvalidParameterError."""
    name = module if isinstance(module, str) else module.__name__ if isinstance(module, type) \
        else type(module).__name__
    key = str(name).lower()
    if key in ("tanh", "relu"):
        return key
    raise InvalidParameterError(f"{where}: activation {name} is not exportable (tanh or relu)")


def plain(value: Any) -> Any:
    """``value`` as plain JSON: scenarios by name, numpy scalars as numbers, tuples as lists; anything
    else by its ``str``."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return plain(value.item())
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if np.isfinite(value) else str(value)
    name = getattr(value, "name", None)
    return name if isinstance(name, str) and hasattr(value, "graph") else str(value)


def trained_on(task: Any = None, scenario: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The ``task``, ``definition_hash`` and ``scenario`` fields of a spec: a benchmark task's id and
    hash, else the plain-JSON scenario options."""
    if task is not None:
        return {"task": str(task.id), "definition_hash": str(task.definition_hash()), "scenario": None}
    return {"task": None, "definition_hash": None, "scenario": None if scenario is None else plain(scenario)}
