"""simulate(): the paper's open-loop runs row by row, policies, validation, divergence, seeding."""

from __future__ import annotations

import warnings
from typing import Any

import networkx as nx
import numpy as np
import pytest
import scipy.linalg
from conftest import PAPER_X0, dense_plant, paper_matrix
from scipy.integrate import solve_ivp

import consensus_env as ce
from consensus_env.core import ConsensusCore
from consensus_env.errors import InvalidParameterError
from consensus_env.simulate import num_steps, simulate, simulate_batch

LAP3 = nx.laplacian_matrix(nx.path_graph(3)).toarray().astype(float)


def test_paper_d_1001_rows_match_exact_solution_at_every_row() -> None:
    tr = ce.simulate(ce.make_scenario("paper-d"), None, horizon=10.0, dt=0.01)
    assert tr.x.shape == (1001, 3) and tr.r.shape == (1001, 3) and tr.t.shape == (1001,)
    assert tr.u.shape == (1000, 3) and not tr.u.any()
    assert not tr.diverged
    np.testing.assert_allclose(tr.t, np.arange(1001) * 0.01, rtol=0, atol=1e-12)
    a = paper_matrix("d")
    step = scipy.linalg.expm(a * 0.01)
    for k in (0, 1, 2, 17, 500, 999, 1000):  # spot rows straight from expm(A t_k)
        exact = scipy.linalg.expm(a * tr.t[k]) @ PAPER_X0
        assert np.max(np.abs(tr.x[k] - exact)) <= 1e-9 * np.max(np.abs(exact))
    # every row: x_k = expm(A t_k) x0, via powers of the one-step matrix, rounding-controlled
    exact_rows = np.empty_like(tr.x)
    v = PAPER_X0.copy()
    for k in range(1001):
        exact_rows[k] = v
        v = step @ v
    rel = np.max(np.abs(tr.x - exact_rows), axis=1) / np.max(np.abs(exact_rows), axis=1)
    assert rel.max() <= 1e-9
    for k in range(0, 1001, 100):
        np.testing.assert_allclose(tr.r[k], scipy.linalg.expm(-LAP3 * tr.t[k]) @ PAPER_X0, rtol=1e-10)


@pytest.mark.parametrize("case", ["a", "b", "c", "d"])
def test_paper_cases_final_state(case: str) -> None:
    tr = simulate(f"paper-{case}", horizon=10.0, dt=0.01)
    exact = scipy.linalg.expm(paper_matrix(case) * 10.0) @ PAPER_X0
    assert np.max(np.abs(tr.x[-1] - exact)) / np.max(np.abs(exact)) <= 1e-9
    m = tr.metrics()
    assert m["final_error"] == pytest.approx(np.max(np.abs(exact - 0.6)), rel=1e-8, abs=1e-12)
    assert m["control_effort"] == 0.0 and m["diverged"] is False
    # reference model: average preserved, consensus at 0.6 reached (Remark 1's point)
    np.testing.assert_allclose(tr.r.mean(axis=1), 0.6, atol=1e-12)
    assert np.max(np.abs(tr.r[-1] - 0.6)) < 1e-4


def test_time_varying_simulate_against_solve_ivp() -> None:
    sc = ce.make_scenario("time-varying", n_agents=6, amplitude=0.5, frequency=2.0)
    tr = simulate(sc, horizon=3.0, dt=0.01, seed=11)
    x0, c = sc.sample(np.random.default_rng(11))
    g = sc.graph.to_networkx()

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        al = c.alpha_bar * (1 + sc.amplitude * np.sin(c.omega[0] * t + c.phase_alpha[:, 0]))
        be = c.beta_bar * (1 + sc.amplitude * np.sin(c.omega[0] * t + c.phase_beta[:, 0]))
        return dense_plant(g, al, be) @ x

    ref = solve_ivp(rhs, (0, 3.0), x0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=tr.t[::50])
    np.testing.assert_allclose(tr.x[::50], ref.y.T, rtol=0, atol=1e-8)


# ----------------------------------------------------------------------------- policies
def test_callable_constant_policy_is_held_input() -> None:
    u = np.array([0.5, -1.0, 2.0])
    calls: list[tuple[float, np.ndarray, np.ndarray]] = []

    def policy(t: float, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        calls.append((t, x.copy(), r.copy()))
        return u

    tr = simulate("paper-b", policy, horizon=2.0, dt=0.05)
    assert len(calls) == 40
    np.testing.assert_allclose([c[0] for c in calls], tr.t[:-1], atol=1e-12)
    np.testing.assert_array_equal(np.array([c[1] for c in calls]), tr.x[:-1])
    np.testing.assert_array_equal(np.array([c[2] for c in calls]), tr.r[:-1])
    np.testing.assert_array_equal(tr.u, np.tile(u, (40, 1)))
    aug = np.zeros((4, 4))
    aug[:3, :3], aug[:3, 3] = paper_matrix("b"), u
    exact = (scipy.linalg.expm(aug * 2.0) @ np.append(PAPER_X0, 1.0))[:3]
    np.testing.assert_allclose(tr.x[-1], exact, rtol=1e-10)
    assert tr.metrics()["control_effort"] == pytest.approx(2.0 * np.sum(u**2))


def test_callable_feedback_policy_against_stepwise_solve_ivp() -> None:
    """u_k = -2 (x_k - r_k) held over each step; truth: solve_ivp step by step with u held."""
    dt, k = 0.1, 20
    tr = simulate("paper-c", lambda t, x, r: -2.0 * (x - r), horizon=k * dt, dt=dt)
    a = paper_matrix("c")
    x, r = PAPER_X0.copy(), PAPER_X0.copy()
    for step in range(k):
        u = -2.0 * (x - r)
        np.testing.assert_allclose(tr.u[step], u, rtol=1e-9, atol=1e-12)
        x = solve_ivp(lambda t, z, u=u: a @ z + u, (0, dt), x, method="DOP853", rtol=1e-12,
                      atol=1e-13).y[:, -1]
        r = scipy.linalg.expm(-LAP3 * dt) @ r
        np.testing.assert_allclose(tr.x[step + 1], x, rtol=1e-9, atol=1e-11)


def test_callable_policy_is_clipped_to_u_max() -> None:
    tr = simulate(ce.make_scenario("paper-a", u_max=2.0), lambda t, x, r: np.array([100.0, -100.0, 1.0]),
                  horizon=1.0, dt=0.1)
    np.testing.assert_array_equal(tr.u, np.tile([2.0, -2.0, 1.0], (10, 1)))


class ConstantController:
    """A minimal Controller: a fixed action per agent; records what it was given."""

    def __init__(self, action: float) -> None:
        self.action = action
        self.attached: Any = None
        self.resets = 0
        self.observations: list[np.ndarray] = []

    def attach(self, core: ConsensusCore) -> None:
        self.attached = core

    def reset(self) -> None:
        self.resets += 1

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        self.observations.append(np.array(observation))
        return np.full((observation.shape[0], 1), self.action), state


def test_controller_path() -> None:
    ctrl = ConstantController(0.3)
    sc = ce.make_scenario("paper-a")
    tr = simulate(sc, ctrl, horizon=1.0, dt=0.1)
    assert isinstance(ctrl.attached, ConsensusCore) and ctrl.resets == 1
    assert len(ctrl.observations) == 10
    d = sc.graph.max_degree
    for k, obs in enumerate(ctrl.observations):
        assert obs.shape == (3, 3 + 3 * d)
        np.testing.assert_array_equal(obs[:, 0], tr.x[k])
        np.testing.assert_array_equal(obs[:, 1], tr.r[k])
    np.testing.assert_allclose(tr.u, 3.0)  # u = u_max * action
    aug = np.zeros((4, 4))
    aug[:3, :3], aug[:3, 3] = paper_matrix("a"), 3.0
    np.testing.assert_allclose(tr.x[-1], (scipy.linalg.expm(aug) @ np.append(PAPER_X0, 1.0))[:3], rtol=1e-10)


def test_bad_policy_is_rejected() -> None:
    with pytest.raises(InvalidParameterError, match="policy"):
        simulate("paper-a", 5, horizon=1.0, dt=0.1)


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize(("horizon", "dt", "match"), [
    (1.0, 0.3, r"horizon.*multiple of dt"), (10.005, 0.01, r"horizon.*multiple"),
    (1.0, 0.0, r"dt.*> 0"), (1.0, -0.1, r"dt.*> 0"), (1.0, float("nan"), r"dt"),
    (0.0, 0.1, r"horizon.*> 0"), (-1.0, 0.1, r"horizon"), (float("inf"), 0.1, r"horizon"),
    (0.05, 0.1, r"horizon"),
])
def test_horizon_and_dt_validation(horizon: float, dt: float, match: str) -> None:
    with pytest.raises(InvalidParameterError, match=match):
        simulate("paper-a", horizon=horizon, dt=dt)
    with pytest.raises(ValueError, match=match):
        num_steps(horizon, dt)


def test_num_steps() -> None:
    assert num_steps(10.0, 0.01) == 1000
    assert num_steps(1.0, 0.1) == 10
    assert num_steps(3.0, 1.5) == 2


# ----------------------------------------------------------------------------- divergence, seeds
def test_divergence_stops_the_run() -> None:
    sc = ce.make_scenario("paper-a", alpha=(-30.0, -30.0, -30.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tr = simulate(sc, horizon=10.0, dt=0.01)
    assert tr.diverged
    k = len(tr.t) - 1
    assert 10 < k < 1000
    assert tr.x.shape == (k + 1, 3) and tr.r.shape == (k + 1, 3) and tr.u.shape == (k, 3)
    assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.r))
    assert np.max(np.abs(tr.x[-1])) > 1e6 and np.max(np.abs(tr.x[:-1])) <= 1e6  # stops at the crossing
    np.testing.assert_allclose(tr.t, np.arange(k + 1) * 0.01, atol=1e-12)
    assert np.all(np.diff(tr.t) > 0)
    m = tr.metrics()
    assert m["diverged"] is True and np.isfinite(m["final_error"])
    # the crossing time from the exact solution: first t_k with max|x| > 1e6
    a = 30.0 * np.eye(3) + (paper_matrix("a") + np.diag([1.0, 2.0, 1.0]))  # -alpha_i = +30
    norms = [np.max(np.abs(scipy.linalg.expm(a * 0.01 * j) @ PAPER_X0)) for j in range(k - 1, k + 1)]
    assert norms[0] <= 1e6 < norms[1]


def test_seeds() -> None:
    for name in ("constant", "time-varying", "antagonistic"):
        a = simulate(name, horizon=1.0, dt=0.05, seed=3)
        b = simulate(name, horizon=1.0, dt=0.05, seed=3)
        c = simulate(name, horizon=1.0, dt=0.05, seed=4)
        assert np.array_equal(a.x, b.x) and np.array_equal(a.r, b.r)
        assert not np.array_equal(a.x, c.x)


# ----------------------------------------------------------------------------- one episode loop
@pytest.mark.parametrize("name", ["time-varying", "noisy-links"])
def test_simulate_and_the_vector_env_are_the_same_loop(name: str) -> None:
    """simulate_batch drives the environments' engine: the vector env seeded alike (float64
    observations, the same controller, the same actions) gives the same trajectory bit for bit,
    with network conditions (links, noise) too."""
    from baselines import AdaptiveController, make_context
    from consensus_env.envs.vector_env import ConsensusVectorEnv

    sc = ce.make_scenario("time-varying", n_agents=6) if name == "time-varying" else ce.make_scenario(
        "time-varying", n_agents=6, link_model="bernoulli", link_drop_prob=0.2, obs_noise_std=0.01)
    seeds, k, dt = [3, 8], 25, 0.02
    tr = simulate_batch(sc, AdaptiveController(make_context(sc, dt=dt)), horizon=k * dt, dt=dt, seeds=seeds)
    env = ConsensusVectorEnv(2, sc, dt=dt, max_cycles=k, obs_dtype=np.float64)
    ctl = AdaptiveController(make_context(sc, dt=dt))
    ctl.reset()
    obs, _ = env.reset(seed=seeds)
    xs, us = [env.core.x.copy()], []
    for step in range(k):
        a, _ = ctl.predict(obs.reshape(2 * 6, -1), episode_start=np.full(12, step == 0))
        obs, *_ = env.step(a.reshape(2, 6))
        xs.append(env.core.x.copy())
        us.append(env.u_max * env._engine.prev_action)
    np.testing.assert_array_equal(tr.x, np.stack(xs))
    np.testing.assert_array_equal(tr.u, np.stack(us))


def test_simulate_seeds_equal_gymnasium_seeding() -> None:
    """Row b is drawn from np.random.default_rng(seeds[b]), which is gymnasium's np_random(seed):
    simulate equals the parallel env reset with the same seed, under zero input."""
    env = ce.parallel_env("time-varying", max_cycles=10, dt=0.05)
    env.reset(seed=17)
    states = [env.state()]
    for _ in range(10):
        env.step({a: np.zeros(1, np.float32) for a in env.agents})
        states.append(env.state())
    tr = simulate("time-varying", horizon=0.5, dt=0.05, seed=17)
    n = tr.x.shape[1]
    np.testing.assert_array_equal(np.stack(states)[:, :n], tr.x.astype(np.float32))


def test_simulate_rejects_bad_policies_and_seeds_with_one_line_errors() -> None:
    from consensus_env.errors import InvalidActionError

    with pytest.raises(InvalidActionError, match=r"policy: returned inputs of shape \(2,\), expected \(3,\)"):
        simulate("paper-a", lambda t, x, r: np.zeros(2), horizon=1.0, dt=0.1)
    with pytest.raises(InvalidActionError, match="policy: its inputs: must be real numbers"):
        simulate("paper-a", lambda t, x, r: "go", horizon=1.0, dt=0.1)
    with pytest.raises(InvalidActionError, match=r"predict returned \(2, 1\) actions, expected \(3, 1\)"):
        simulate("paper-a", _WrongShape(0.0), horizon=1.0, dt=0.1)
    with pytest.raises(InvalidParameterError, match=r"seed: must be None or an int >= 0, got -1"):
        simulate("paper-a", horizon=1.0, dt=0.1, seed=-1)
    with pytest.raises(InvalidParameterError, match="seeds: must be a sequence"):
        simulate_batch("paper-a", horizon=1.0, dt=0.1, seeds=None)  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError, match="seeds: need at least one"):
        simulate_batch("paper-a", horizon=1.0, dt=0.1, seeds=[])


def test_simulate_names_a_tensor_that_requires_grad() -> None:
    torch = pytest.importorskip("torch")
    from consensus_env.errors import InvalidActionError

    def policy(t: float, x: np.ndarray, r: np.ndarray) -> Any:
        return torch.zeros(3, requires_grad=True)

    with pytest.raises(InvalidActionError, match=r"tensor numpy cannot read.*detach"):
        simulate("paper-a", policy, horizon=1.0, dt=0.1)
    tr = simulate("paper-a", lambda t, x, r: torch.ones(3), horizon=1.0, dt=0.1)  # a plain CPU tensor is read
    np.testing.assert_allclose(tr.u, 1.0)


class _WrongShape(ConstantController):
    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return np.zeros((2, 1)), state


def test_step_counts_and_trajectories_beyond_any_machine_are_refused() -> None:
    """A step count that overflows (horizon / dt = inf) is refused by num_steps; one that is
    finite but whose trajectory cannot fit in memory by simulate, before it allocates."""
    from consensus_env.errors import MemoryLimitError

    for horizon, dt in ((1e300, 1e-300), (1.0, 5e-324)):
        with pytest.raises(InvalidParameterError, match=r"horizon, dt: horizon / dt = .* overflows"):
            num_steps(horizon, dt)
    with pytest.raises(MemoryLimitError, match=r"horizon, dt, seeds: a trajectory of 10000000000001 steps"):
        simulate("paper-a", horizon=1e8, dt=1e-5)
