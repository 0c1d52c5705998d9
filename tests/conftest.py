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
