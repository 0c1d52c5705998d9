"""Shared test configuration: hypothesis profiles and small independent reference helpers.

Hypothesis profiles (pick one with ``HYPOTHESIS_PROFILE=<name>``):

* ``default``: a moderate number of examples for local runs;
* ``ci``: fewer examples, derandomised (the same examples every run), for the CI time budget;
  chosen automatically when the ``CI`` environment variable is set;
* ``long``: many examples, for a soak run before a release.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Any

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("default", max_examples=25, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", max_examples=15, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "default"))

#: Counters of the fuzz tests (tests/test_fuzz_envs.py): env steps per view, printed at the end
#: of the session and, with ``FUZZ_REPORT=path``, written there as JSON.
FUZZ_STATS: dict[str, int] = {}

# The paper's Figure 1 / Remark 1, typed in from the paper (not from the package):
# (alpha_1, alpha_2, alpha_3), (beta_12, beta_21, beta_23, beta_32); x0 = (0.2, 0.4, 1.2).
PAPER_X0 = np.array([0.2, 0.4, 1.2])
PAPER = {
    "a": ((1.0, 2.0, 1.0), (1.0, 1.0, 1.0, 1.0)),
    "b": ((1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)),
    "c": ((1.0, 2.0, 1.0), (-1.0, -1.0, 1.0, 1.0)),
    "d": ((1.0, 1.5, 1.0), (1.0, 1.0, 1.0, 1.0)),
}


def paper_matrix(case: str) -> np.ndarray:
    """The 3x3 plant matrix of a paper case, written out by hand:
    ``dx1 = -a1 x1 + b12 x2``, ``dx2 = -a2 x2 + b21 x1 + b23 x3``, ``dx3 = -a3 x3 + b32 x2``."""
    (a1, a2, a3), (b12, b21, b23, b32) = PAPER[case]
    return np.array([[-a1, b12, 0.0], [b21, -a2, b23], [0.0, b32, -a3]])


def directed_edges(g: nx.Graph) -> list[tuple[int, int]]:
    """Both directions of every edge, sorted by (receiver, neighbour): the documented order."""
    return sorted([(int(i), int(j)) for i, j in g.edges] + [(int(j), int(i)) for i, j in g.edges])


def dense_plant(g: nx.Graph, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """``A = -diag(alpha) + sum_k beta_k e_{i_k} e_{j_k}^T`` built from networkx, independently."""
    a = -np.diag(np.asarray(alpha, dtype=np.float64))
    for k, (i, j) in enumerate(directed_edges(g)):
        a[i, j] += beta[k]
    return a


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def sb3_adapter(*args: Any, **kwargs: Any) -> Any:
    """``SharedPolicyVecEnv(*args, **kwargs)``; skips the calling test where stable-baselines3 (the
    ``train`` extra) is not installed, so the rest of its module runs with ``.[dev]`` alone."""
    pytest.importorskip("stable_baselines3")
    from consensus_env.wrappers import SharedPolicyVecEnv

    return SharedPolicyVecEnv(*args, **kwargs)


# ---------------------------------------------------------------------------- dtypes of actions
#: Every dtype numpy offers, one per kind and size (``np.sctypeDict``'s types); the real ones
#: (kinds ``i``, ``u``, ``f``) are actions, the others (bool, complex, str, bytes, object,
#: datetime, timedelta, void) are not.
NUMPY_DTYPES: list[np.dtype[Any]] = sorted({np.dtype(t) for t in np.sctypeDict.values()}, key=str)
REAL_NUMPY = [d for d in NUMPY_DTYPES if d.kind in "iuf"]
OTHER_NUMPY = [d for d in NUMPY_DTYPES if d.kind not in "iuf"]


def refused_array(dtype: np.dtype[Any], shape: tuple[int, ...]) -> np.ndarray:
    """An array of a dtype that is not an action (its content does not matter); the flexible ones
    with a size (``U1``, ``S1``, ``V8``, ``M8[s]``, ``m8[s]``)."""
    if dtype.kind == "V":
        return np.zeros(shape, dtype=np.dtype((np.void, 8)))
    if dtype.kind in "Mm":
        return np.zeros(shape, dtype=np.dtype(f"{dtype.kind}8[s]"))
    if dtype.kind in "US" and not dtype.itemsize:
        return np.zeros(shape, dtype=np.dtype(f"{dtype.kind}1"))
    return np.zeros(shape, dtype=dtype)


def in_dtype(values: np.ndarray, dtype: np.dtype[Any]) -> np.ndarray:
    """``values`` (floats) cast to a real ``dtype`` (absolute values for an unsigned one)."""
    return (np.abs(values) if dtype.kind == "u" else values).astype(dtype)


def torch_dtypes() -> tuple[list[Any], list[Any]]:
    """(real, refused): every dtype torch can hold values of in a plain tensor, split by what an
    action may be (bool and complex are refused); ``([], [])`` without torch."""
    try:
        import torch
    except ImportError:
        return [], []
    real: list[Any] = []
    refused: list[Any] = []
    for name in sorted(dir(torch)):
        d = getattr(torch, name)
        if not isinstance(d, torch.dtype):
            continue
        try:
            with warnings.catch_warnings():  # (complex32, the quantised types: experimental or deprecated)
                warnings.simplefilter("ignore")
                torch.ones(2, dtype=d).to(torch.float64)
        except (RuntimeError, NotImplementedError, TypeError):
            continue  # (quantised, sub-byte and packed types: no plain tensor of their values)
        (refused if d is torch.bool or d.is_complex else real).append(d)
    return sorted(set(real), key=str), sorted(set(refused), key=str)


def torch_in_dtype(values: np.ndarray, dtype: Any) -> Any:
    """``values`` (floats) as a tensor of a real torch ``dtype``: absolute values for an unsigned
    one, and 1 where the format has no value (``float8_e8m0fnu`` holds neither 0 nor negatives)."""
    import torch

    a = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float64))
    if not dtype.is_signed:
        a = a.abs()
    return torch.where(torch.isfinite(a.to(dtype).to(torch.float64)), a, 1.0).to(dtype)


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: Any) -> None:
    """Print the fuzzed step counts (when the fuzz tests ran)."""
    if not FUZZ_STATS:
        return
    profile = settings.get_current_profile_name()
    parts = ", ".join(f"{k}={v}" for k, v in sorted(FUZZ_STATS.items()) if k != "env_steps")
    terminalreporter.write_line(f"fuzz (hypothesis profile {profile!r}): {FUZZ_STATS.get('env_steps', 0)} "
                                f"env steps fuzzed ({parts})")
    path = os.environ.get("FUZZ_REPORT")
    if path:
        with open(path, "w", encoding="utf-8") as f:
            json.dump({"profile": profile, "exitstatus": int(exitstatus), **FUZZ_STATS}, f, indent=2)
