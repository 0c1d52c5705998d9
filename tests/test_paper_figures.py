"""The paper's Figures 1 and 2 through the PettingZoo env (dt = 0.01), against independent solutions."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

import consensus_env as ce
from baselines import AdaptiveController, OracleController, ZeroController

X0 = np.array([0.2, 0.4, 1.2])
CASES = {  # typed from the paper: (alpha_1..3), (beta_12, beta_21, beta_23, beta_32)
    "a": ((1.0, 2.0, 1.0), (1.0, 1.0, 1.0, 1.0)),
    "b": ((1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)),
    "c": ((1.0, 2.0, 1.0), (-1.0, -1.0, 1.0, 1.0)),
    "d": ((1.0, 1.5, 1.0), (1.0, 1.0, 1.0, 1.0)),
}


def remark5_continuous(case: str, t_eval: list[float]) -> np.ndarray:
    """Plant + reference + eqs. (6)-(8) for the 3-agent line, written out term by term, with
    k = (5, 5, 0), gamma = 5, zero initial estimates; solve_ivp at rtol = atol = 1e-10."""
    (a1, a2, a3), (b12, b21, b23, b32) = CASES[case]
    k1, k2, k3, g = 5.0, 5.0, 0.0, 5.0

    def rhs(t: float, s: np.ndarray) -> list[float]:
        x1, x2, x3, r1, r2, r3, w1, w2, w3, w12, w21, w23, w32 = s
        e1, e2, e3 = x1 - r1, x2 - r2, x3 - r3
        u1 = -k1 * e1 - w1 * x1 - w12 * x2
        u2 = -k2 * e2 - w2 * x2 - w21 * x1 - w23 * x3
        u3 = -k3 * e3 - w3 * x3 - w32 * x2
        return [
            -a1 * x1 + b12 * x2 + u1, -a2 * x2 + b21 * x1 + b23 * x3 + u2, -a3 * x3 + b32 * x2 + u3,
            -(r1 - r2), -(r2 - r1) - (r2 - r3), -(r3 - r2),
            g * x1 * e1, g * x2 * e2, g * x3 * e3,
            g * x2 * e1, g * x1 * e2, g * x3 * e2, g * x2 * e3,
        ]

    s0 = np.concatenate([X0, X0, np.zeros(7)])
    sol = solve_ivp(rhs, (0.0, max(t_eval)), s0, method="DOP853", rtol=1e-10, atol=1e-10, t_eval=t_eval)
    assert sol.success
    return np.asarray(sol.y[:3].T)


def run_env(case: str, make_controller: type, steps: int, record: tuple[int, ...]) -> dict[int, np.ndarray]:
    """Drive the PettingZoo parallel env with a controller's act(); x from env.state() at the
    recorded step counts."""
    env = ce.parallel_env(f"paper-{case}", dt=0.01, max_cycles=steps)
    ctl = (AdaptiveController.paper_settings(env) if make_controller is AdaptiveController
           else make_controller(env))
    obs, _ = env.reset(seed=0)
    ctl.reset()
    xs: dict[int, np.ndarray] = {0: env.state()[:3].astype(np.float64)}
    for step in range(1, steps + 1):
        actions = ctl.act(obs)
        assert all(abs(float(a[0])) < 1.0 for a in actions.values())  # never saturates (u_max = 10)
        obs, _, terms, truncs, _ = env.step(actions)
        assert not any(terms.values())
        if step in record:
            xs[step] = env.state()[:3].astype(np.float64)
    assert all(truncs.values()) and env.agents == []
    return xs


@pytest.mark.parametrize("case", "abcd")
def test_figure2_through_pettingzoo_env(case: str) -> None:
    """Remark 5 settings: x(20) within 1e-3 of 0.6, x(5) within 2e-3 of the continuous solution."""
    xs = run_env(case, AdaptiveController, 2000, (500, 2000))
    ref = remark5_continuous(case, [5.0])
    np.testing.assert_allclose(xs[0], X0, atol=1e-7)
    np.testing.assert_allclose(xs[500], ref[0], atol=2e-3)
    np.testing.assert_allclose(xs[2000], 0.6, atol=1e-3)


@pytest.mark.parametrize("case", "abcd")
def test_figure1_through_pettingzoo_env(case: str) -> None:
    """Zero input: x(20) = expm(A 20) x0; only case (a) averages to 0.6 (Remark 1)."""
    (a1, a2, a3), (b12, b21, b23, b32) = CASES[case]
    a = np.array([[-a1, b12, 0.0], [b21, -a2, b23], [0.0, b32, -a3]])
    exact = scipy.linalg.expm(a * 20.0) @ X0
    xs = run_env(case, ZeroController, 2000, (2000,))
    np.testing.assert_allclose(xs[2000], exact, rtol=1e-6)  # float32 state readout
    assert (np.abs(xs[2000] - 0.6).max() < 1e-3) == (case == "a")


def test_oracle_through_pettingzoo_env_tracks_reference() -> None:
    env = ce.parallel_env("paper-c", dt=0.01, max_cycles=500)
    ctl = OracleController(env)
    obs, _ = env.reset(seed=0)
    for _ in range(500):
        obs, *_ = env.step(ctl.act(obs))
    s = env.state().astype(np.float64)
    np.testing.assert_allclose(s[:3], s[3:], atol=1e-5)  # float32 actions and readout
    np.testing.assert_allclose(env.core.x[0], env.core.r[0], atol=1e-6)
