"""The Pomet--Praly projection: its formula, and that it keeps every estimate within its bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

import consensus_env as ce
from baselines import AdaptiveController, make_context, projected_euler_step, projection, projection_function


def proj_by_hand(theta: float, y: float, w_max: float, eps: float) -> float:
    """Scalar projection written out from the docstring formula, one case at a time."""
    f = ((1 + eps) * theta**2 - w_max**2) / (eps * w_max**2)
    df = 2 * (1 + eps) * theta / (eps * w_max**2)
    if f > 0 and y * df > 0:
        return y - y * f
    return y


@given(theta=st.floats(-20, 20), y=st.floats(-1e3, 1e3), w_max=st.floats(0.1, 10), eps=st.floats(0.01, 1))
def test_projection_matches_formula(theta: float, y: float, w_max: float, eps: float) -> None:
    got = float(projection(np.array(theta), np.array(y), w_max, eps))
    assert got == pytest.approx(proj_by_hand(theta, y, w_max, eps), rel=1e-12, abs=1e-12)


def test_projection_cases() -> None:
    w, eps = 2.0, 0.1
    inner = w / np.sqrt(1 + eps)
    # inside the inner set the law is untouched, whatever the direction
    assert projection(np.array(0.9 * inner), np.array(3.0), w, eps) == 3.0
    # on the outer bound the outward rate is exactly zero, the inward one untouched
    assert projection(np.array(w), np.array(5.0), w, eps) == pytest.approx(0.0, abs=1e-12)
    assert projection(np.array(-w), np.array(-5.0), w, eps) == pytest.approx(0.0, abs=1e-12)
    assert projection(np.array(w), np.array(-5.0), w, eps) == -5.0
    # in the band the outward rate is scaled by 1 - f in (0, 1)
    th = 0.5 * (inner + w)
    f = float(projection_function(np.array(th), w, eps))
    assert 0 < f < 1
    assert projection(np.array(th), np.array(4.0), w, eps) == pytest.approx(4.0 * (1 - f))


@given(
    theta0=st.floats(-1.0, 1.0),
    ys=st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=60),
    gamma=st.floats(1e-3, 1e3),
    dt=st.floats(1e-4, 0.5),
    w_max=st.floats(0.05, 50),
    eps=st.floats(1e-3, 2.0),
)
def test_euler_step_keeps_bound_under_adversarial_input(theta0: float, ys: list[float], gamma: float,
                                                        dt: float, w_max: float, eps: float) -> None:
    theta = np.array([theta0 * w_max])
    for y in ys:
        theta = projected_euler_step(theta, np.array([y]), gamma, dt, w_max, eps)
        assert np.all(np.isfinite(theta))
        assert np.all(np.abs(theta) <= w_max)


def test_continuous_time_law_stays_within_bound() -> None:
    """The continuous law dtheta/dt = gamma Proj(theta, y(t)) with a persistently outward y
    (independent ODE solve): theta approaches but never exceeds w_max."""
    w, eps, gamma = 1.5, 0.2, 50.0
    sol = solve_ivp(lambda t, th: [gamma * proj_by_hand(th[0], 10.0 + 5 * np.sin(3 * t), w, eps)],
                    (0.0, 5.0), [0.0], rtol=1e-10, atol=1e-12, max_step=0.01)
    assert sol.y.max() <= w + 1e-9
    assert sol.y[0, -1] > w / np.sqrt(1 + eps)  # it did push into the band


@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1.0, 1e4))
def test_controller_estimates_stay_within_bound_under_adversarial_input(seed: int, scale: float) -> None:
    """Arbitrary (huge, sign-flipping) observations fed to the controller's own predict: every
    estimate, self and edge, stays within its bound w_max at every step."""
    sc = ce.make_scenario("constant", n_agents=6)
    ctx = make_context(sc, dt=0.05)
    ctl = AdaptiveController(ctx, k=1.0, gamma=200.0, w_max=0.7, eps=0.05)
    ctl.reset()
    gen = np.random.default_rng(seed)
    ob = ctx.observation_builder
    for _ in range(40):
        x = gen.normal(size=(2, 6)) * scale
        r = gen.normal(size=(2, 6)) * scale
        ctl.predict(ob.build(x, r).reshape(12, -1))
        est = ctl.estimates()
        assert np.abs(est["w_self"]).max() <= 0.7
        assert np.abs(est["w_edge"]).max() <= 0.7


def test_default_w_max_covers_ideal_estimates() -> None:
    """The default bound's inner set contains every ideal estimate (unit reference weights:
    w_i* = d_i - alpha_i(t), w_ij* = beta_ij(t) - 1) the scenario can draw, at the extremes of
    the time variation, so projection never excludes the ideal values."""
    from baselines import default_w_max

    for name, ov in [("paper-c", {}), ("constant", {"n_agents": 20, "graph": "erdos-renyi"}),
                     ("time-varying", {"amplitude": 0.5}), ("antagonistic", {})]:
        sc = ce.make_scenario(name, **ov)
        deg = np.array([len(list(sc.graph.to_networkx().neighbors(i))) for i in range(sc.n_agents)])
        inner = default_w_max(sc) / np.sqrt(1.1)
        gen = np.random.default_rng(0)
        amp = sc.amplitude if sc.time_varying else 0.0
        for _ in range(20):
            _, c = sc.sample(gen)
            for s in (1 - amp, 1 + amp):
                assert np.abs(deg - s * c.alpha_bar).max() < inner
                assert np.abs(s * c.beta_bar - 1).max() < inner
