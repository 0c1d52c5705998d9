"""The privileged oracle (eq. (5) generalised to xi) against closed forms."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np
import pytest
import scipy.linalg

import consensus_env as ce
from baselines import OracleController, make_context
from consensus_env.core import ConsensusCore
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.simulate import simulate_batch


def weighted_laplacian(sc: ce.Scenario) -> np.ndarray:
    """L_xi from networkx, independently of the package's Graph.laplacian."""
    g = sc.graph.to_networkx()
    xi = sc.xi_array()
    for w, (i, j) in zip(xi, sorted(tuple(sorted(e)) for e in g.edges), strict=True):
        g[i][j]["weight"] = w
    lap = nx.laplacian_matrix(g, nodelist=range(sc.n_agents), weight="weight")
    return np.asarray(lap.toarray(), dtype=float)


@pytest.mark.parametrize(("name", "overrides"), [
    ("paper-b", {}), ("paper-c", {}), ("paper-d", {"xi": (2.0, 0.5)}),
    ("constant", {}), ("constant", {"graph": "erdos-renyi", "n_agents": 30}),
    ("antagonistic", {"n_agents": 20}),
])
def test_oracle_tracks_reference_to_round_off(name: str, overrides: dict[str, Any]) -> None:
    """Constant coefficients, exact core: x = r to round-off, and x(T) = expm(-L_xi T) x0."""
    sc = ce.make_scenario(name, **overrides)
    bt = simulate_batch(sc, OracleController(make_context(sc)), horizon=20.0, dt=0.01, seeds=range(3),
                        method="exact")
    scale = np.abs(bt.x).max()
    assert np.abs(bt.x - bt.r).max() < 1e-12 * max(scale, 1.0)
    lxi = weighted_laplacian(sc)
    for b in range(3):
        np.testing.assert_allclose(bt.x[-1, b], scipy.linalg.expm(-lxi * 20.0) @ bt.x[0, b], atol=1e-12)


def test_continuous_form_is_eq5_and_only_first_order_under_zoh() -> None:
    """mode='continuous' is eq. (5) itself: u_i = -(d_i - alpha_i) x_i + sum_j (1 - beta_ij) x_j on
    paper case (b) (written out by hand); held over dt it tracks to O(dt), not to round-off."""
    sc = ce.make_scenario("paper-b")
    ctx = make_context(sc)
    core = ConsensusCore(sc.graph, batch_size=1, dt=0.01)
    x0, c = sc.sample(np.random.default_rng(0))
    core.reset_rows(np.array([0]), x0[None], [c])
    ctl = OracleController(ctx, mode="continuous")
    ctl.attach(core)
    x = np.array([0.3, -0.7, 1.1])
    obs = ctx.observation_builder.build(x[None], x[None])[0]
    a, _ = ctl.predict(obs)
    (a1, a2, a3), (b12, b21, b23, b32) = (1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)
    u = np.array([-(1 - a1) * x[0] + (1 - b12) * x[1],
                  -(2 - a2) * x[1] + (1 - b21) * x[0] + (1 - b23) * x[2],
                  -(1 - a3) * x[2] + (1 - b32) * x[1]])
    np.testing.assert_allclose(a[:, 0] * sc.u_max, u, rtol=1e-14, atol=1e-15)
    for dt in (0.02, 0.01):
        ctl = OracleController(make_context(sc, dt=dt), mode="continuous")
        tr = ce.simulate(sc, ctl, horizon=10.0, dt=dt)
        err = np.abs(tr.x - tr.r).max()
        assert 1e-6 < err < 0.1 * dt


def test_time_varying_oracle_tracks_closely() -> None:
    sc = ce.make_scenario("time-varying")
    bt = simulate_batch(sc, OracleController(make_context(sc)), horizon=20.0, dt=0.01, seeds=range(3))
    assert np.abs(bt.x - bt.r).max() < 5e-3


@dataclass
class StandInEnv:
    """A tiny env-like object with the contract attributes."""

    scenario: ce.Scenario
    dt: float
    max_cycles: int
    u_max: float
    observation_builder: LocalObservation
    core: ConsensusCore | None


def test_oracle_is_privileged_and_needs_a_core() -> None:
    sc = ce.make_scenario("paper-c")
    ob = LocalObservation(sc.graph)  # float32, like the env
    env = StandInEnv(sc, 0.01, 100, sc.u_max, ob, None)
    ctl = OracleController(env)
    assert ctl.privileged
    obs = ob.build(np.ones((1, 3)), np.ones((1, 3)))[0]
    with pytest.raises(InvalidParameterError, match="core"):
        ctl.predict(obs)
    # given the env's core (read lazily), it acts through the PettingZoo-style dicts
    core = ConsensusCore(sc.graph, batch_size=1, dt=0.01)
    x0, c = sc.sample(np.random.default_rng(0))
    core.reset_rows(np.array([0]), x0[None], [c])
    env.core = core
    for _ in range(50):
        obs = ob.build(core.x, core.r)[0]
        acts = ctl.act({f"agent_{i}": obs[i] for i in range(3)})
        core.step(sc.u_max * np.array([[acts[f"agent_{i}"][0] for i in range(3)]], dtype=np.float64))
    assert np.abs(core.x - core.r).max() < 1e-6  # float32 actions: tracks to float32 precision
    with pytest.raises(InvalidParameterError, match="mode"):
        OracleController(env, mode="exact")
