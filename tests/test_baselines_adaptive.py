"""The paper's adaptive controller, eqs. (6)-(8), against independent continuous-time solutions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

import consensus_env as ce
from baselines import AdaptiveController, ZeroController, make_context
from consensus_env.errors import InvalidParameterError
from consensus_env.simulate import simulate_batch

X0 = np.array([0.2, 0.4, 1.2])
# Remark 1 cases, typed from the paper: (alpha_1..3), (beta_12, beta_21, beta_23, beta_32)
CASES = {
    "a": ((1.0, 2.0, 1.0), (1.0, 1.0, 1.0, 1.0)),
    "b": ((1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)),
    "c": ((1.0, 2.0, 1.0), (-1.0, -1.0, 1.0, 1.0)),
    "d": ((1.0, 1.5, 1.0), (1.0, 1.0, 1.0, 1.0)),
}
Coef = Callable[[float], np.ndarray]


def directed(sc: ce.Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Receiver i, neighbour j of each directed edge sorted by (i, j) (from networkx), and the
    undirected index of each into the sorted undirected edge list (the xi order)."""
    g = sc.graph.to_networkx()
    und = sorted(tuple(sorted(e)) for e in g.edges)
    pairs = sorted([(i, j) for i, j in und] + [(j, i) for i, j in und])
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    idx = np.array([und.index(tuple(sorted(p))) for p in pairs])
    return i, j, idx


def continuous_closed_loop(sc: ce.Scenario, x0: np.ndarray, alpha: Coef, beta: Coef, k: np.ndarray,
                           gamma: float, t_eval: np.ndarray) -> np.ndarray:
    """Plant (1) + reference (3) + control (6) + update laws (7)-(8) without projection, solved by
    solve_ivp at rtol = atol = 1e-10. Returns x at ``t_eval``, shape ``(len(t_eval), n)``."""
    n = sc.n_agents
    ii, jj, und = directed(sc)
    xi_dir = sc.xi_array()[und]
    e_n = len(ii)

    def rhs(t: float, s: np.ndarray) -> np.ndarray:
        x, r, w, v = s[:n], s[n:2 * n], s[2 * n:3 * n], s[3 * n:]
        e = x - r
        u = -k * e - w * x - np.bincount(ii, weights=v * x[jj], minlength=n)
        dx = -alpha(t) * x + np.bincount(ii, weights=beta(t) * x[jj], minlength=n) + u
        dr = -np.bincount(ii, weights=xi_dir * (r[ii] - r[jj]), minlength=n)
        return np.concatenate([dx, dr, gamma * x * e, gamma * x[jj] * e[ii]])

    s0 = np.concatenate([x0, x0, np.zeros(n + e_n)])
    sol = solve_ivp(rhs, (0.0, float(t_eval[-1])), s0, method="DOP853", rtol=1e-10, atol=1e-10,
                    t_eval=t_eval)
    assert sol.success
    return np.asarray(sol.y[:n].T)


@pytest.mark.parametrize("case", "abcd")
def test_figure2_through_simulate(case: str) -> None:
    sc = ce.make_scenario(f"paper-{case}")
    ctl = AdaptiveController.paper_settings(make_context(sc))
    tr = ce.simulate(sc, ctl, horizon=20.0, dt=0.01)
    alpha, beta = (np.array(v) for v in CASES[case])
    ref = continuous_closed_loop(sc, X0, lambda t: alpha, lambda t: beta, np.array([5.0, 5.0, 0.0]), 5.0,
                                 np.array([0.0, 5.0]))
    np.testing.assert_allclose(tr.x[-1], 0.6, atol=1e-3)
    np.testing.assert_allclose(tr.x[500], ref[1], atol=2e-3)
    # the paper settings never saturate (u_max = 10) and never touch the projection band
    assert np.abs(tr.u).max() < 0.5 * sc.u_max
    assert tr.estimates is not None
    inner = ctl.w_max_self.min() / np.sqrt(1 + ctl.eps)
    assert max(np.abs(tr.estimates["w_self"]).max(), np.abs(tr.estimates["w_edge"]).max()) < inner


def test_weighted_reference_model_remark2() -> None:
    """xi = (2, 0.5) on paper case (b): the plant follows the weighted reference model; compared
    with the independent continuous solution, and x(30) reaches the average 0.6."""
    sc = ce.make_scenario("paper-b", xi=(2.0, 0.5))
    ctl = AdaptiveController(make_context(sc), k=(5.0, 5.0, 0.0), gamma=5.0)
    tr = ce.simulate(sc, ctl, horizon=30.0, dt=0.01)
    alpha, beta = (np.array(v) for v in CASES["b"])
    ref = continuous_closed_loop(sc, X0, lambda t: alpha, lambda t: beta, np.array([5.0, 5.0, 0.0]), 5.0,
                                 np.array([0.0, 2.0, 5.0, 10.0]))
    for i, t in enumerate([0.0, 2.0, 5.0, 10.0]):
        np.testing.assert_allclose(tr.x[round(t / 0.01)], ref[i], atol=2e-3)
    np.testing.assert_allclose(tr.x[-1], 0.6, atol=2e-3)


def test_time_varying_coefficients_match_continuous_solution() -> None:
    """Sinusoidal coefficients (Theorem 1 setting): the sampled controller on the RK4 core
    follows the continuous closed loop whose coefficients are rebuilt here from the draw."""
    sc = ce.make_scenario("paper-c", variation="sinusoidal", amplitude=0.4, frequency=2.0)
    seed = 7
    _, c = sc.sample(np.random.default_rng(seed))
    amp = sc.amplitude

    def alpha(t: float) -> np.ndarray:
        return c.alpha_bar * (1 + amp * (np.sin(c.omega * t + c.phase_alpha) @ c.weight))

    def beta(t: float) -> np.ndarray:
        return c.beta_bar * (1 + amp * (np.sin(c.omega * t + c.phase_beta) @ c.weight))

    ctl = AdaptiveController(make_context(sc), k=(5.0, 5.0, 0.0), gamma=5.0)
    tr = ce.simulate(sc, ctl, horizon=10.0, dt=0.01, seed=seed)
    ref = continuous_closed_loop(sc, X0, alpha, beta, np.array([5.0, 5.0, 0.0]), 5.0,
                                 np.array([0.0, 2.5, 5.0, 10.0]))
    for i, t in enumerate([0.0, 2.5, 5.0, 10.0]):
        np.testing.assert_allclose(tr.x[round(t / 0.01)], ref[i], atol=2e-3)


def test_theorem1_late_tracking_error_falls_with_gamma() -> None:
    """Remark 4: under sinusoidal variation, larger learning rates shrink the late-time tracking
    error; strictly monotone over gamma = 1, 5, 25, 100 for every seed."""
    sc = ce.make_scenario("time-varying")  # 10-agent ring, amplitude 0.2, 1 rad/s
    errs = []
    for gamma in (1.0, 5.0, 25.0, 100.0):
        ctl = AdaptiveController(make_context(sc), k=1.0, gamma=gamma)
        bt = simulate_batch(sc, ctl, horizon=25.0, dt=0.01, seeds=range(8))
        late = np.sum((bt.x - bt.r) ** 2, axis=2)[bt.t >= 12.5]  # (K', B)
        errs.append(np.sqrt(late.mean(axis=0)))
    errs_arr = np.array(errs)  # (4 gammas, 8 seeds)
    assert np.all(np.diff(errs_arr, axis=0) < 0), errs_arr
    assert np.all(errs_arr[-1] < 0.2 * errs_arr[0])


@pytest.mark.parametrize(("graph", "n", "params"), [
    ("erdos-renyi", 30, {}),
    ("small-world", 100, {"k": 6, "p": 0.3}),
    ("erdos-renyi", 200, {}),
])
def test_theorem2_random_graphs_reach_average_consensus(graph: str, n: int, params: dict[str, float]) -> None:
    """Constant unknown coefficients on random connected graphs: the adaptive controller drives
    x to the average of x0 (here within 5e-3 after 10 s), where zero input does not."""
    sc = ce.make_scenario("constant", graph=graph, n_agents=n, graph_params=params)
    ctx = make_context(sc)
    seeds = range(3 if n < 200 else 2)
    bt = simulate_batch(sc, AdaptiveController(ctx, k=5.0, gamma=5.0), horizon=10.0, dt=0.01, seeds=seeds)
    avg = bt.x[0].mean(axis=1, keepdims=True)
    assert not bt.diverged.any()
    assert np.abs(bt.x[-1] - avg).max() < 5e-3
    assert np.abs(bt.u).max() < sc.u_max  # unsaturated, so the theorem's setting holds
    zero = simulate_batch(sc, ZeroController(ctx), horizon=10.0, dt=0.01, seeds=seeds)
    assert np.all(np.abs(zero.x[-1] - avg).max(axis=1) > 0.1)


def _obs(sc: ce.Scenario, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    return make_context(sc).observation_builder.build(x[None], r[None])[0]


def test_distributed_agent_i_uses_only_its_own_row_and_estimates() -> None:
    sc = ce.make_scenario("constant", n_agents=8)  # ring: agent 0's neighbours are 1 and 7
    assert sorted(sc.graph.neighbors(0).tolist()) == [1, 7]
    gen = np.random.default_rng(3)

    def fresh() -> AdaptiveController:
        return AdaptiveController(make_context(sc), k=2.0, gamma=3.0, w0=0.3)

    for j in (4, 1):  # a non-neighbour, then a neighbour of agent 0
        ref, mod = fresh(), fresh()
        for _ in range(3):  # over several steps, so the estimates have moved
            x, r = gen.uniform(size=8), gen.uniform(size=8)
            obs = _obs(sc, x, r)
            obs_mod = obs.copy()
            obs_mod[j] = gen.normal(size=obs.shape[1]) * 10  # agent j's whole observation row
            a_ref, _ = ref.predict(obs)
            a_mod, _ = mod.predict(obs_mod)
            assert a_mod[0, 0] == a_ref[0, 0]
            assert a_mod[j, 0] != a_ref[j, 0]
        # agent j's own estimates, changed: agent 0's next action is unchanged
        mod.w_self[0, j] += 5.0
        mod.w_nbr[0, j] -= 5.0
        obs = _obs(sc, gen.uniform(size=8), gen.uniform(size=8))
        ref2, mod2 = fresh(), fresh()
        ref2.w_self, ref2.w_nbr = ref.w_self.copy(), ref.w_nbr.copy()
        mod2.w_self, mod2.w_nbr = mod.w_self.copy(), mod.w_nbr.copy()
        ref2.batch_size = mod2.batch_size = 1
        a_ref, _ = ref2.predict(obs)
        a_mod, _ = mod2.predict(obs)
        assert a_mod[0, 0] == a_ref[0, 0]
        assert a_mod[j, 0] != a_ref[j, 0]
    # agent 0's own row does matter
    x, r = gen.uniform(size=8), gen.uniform(size=8)
    obs = _obs(sc, x, r)
    obs2 = obs.copy()
    obs2[0, :3] += 0.5
    assert fresh().predict(obs)[0][0, 0] != fresh().predict(obs2)[0][0, 0]


def test_batch_rows_equal_single_runs_and_episode_start_resets_rows() -> None:
    sc = ce.make_scenario("constant", n_agents=6)
    ctx = make_context(sc)
    bt = simulate_batch(sc, AdaptiveController(ctx), horizon=2.0, dt=0.01, seeds=[5, 6, 7])
    for b, seed in enumerate([5, 6, 7]):
        single = ce.simulate(sc, AdaptiveController(ctx), horizon=2.0, dt=0.01, seed=seed)
        np.testing.assert_allclose(bt.x[:, b], single.x, rtol=1e-12, atol=1e-14)
    ctl = AdaptiveController(ctx, w0=0.1)
    ob = ctx.observation_builder
    gen = np.random.default_rng(0)
    obs = ob.build(gen.uniform(size=(2, 6)), gen.uniform(size=(2, 6))).reshape(12, -1)
    for _ in range(5):
        ctl.predict(obs)
    assert np.all(ctl.w_self != 0.1)
    starts = np.zeros(12, dtype=bool)
    starts[6:] = True  # restart copy 1 only
    moved = ctl.w_self[0].copy()
    ctl.predict(obs, episode_start=starts)
    fresh = AdaptiveController(ctx, w0=0.1)
    fresh.predict(obs[6:])
    np.testing.assert_array_equal(ctl.w_self[1], fresh.w_self[0])
    assert np.all(ctl.w_self[0] != moved)
    with pytest.raises(InvalidParameterError, match="reset"):
        ctl.predict(obs[:6])
    ctl.reset()
    a, state = ctl.predict(obs[:6])
    assert a.shape == (6, 1) and state is None


@pytest.mark.parametrize("k", [0.0, (0.0, 0.0, 0.0), (5.0, -1.0, 0.0), (5.0, 5.0), (np.nan, 1.0, 1.0), "x"])
def test_k_validation_names_k(k: object) -> None:
    ctx = make_context("paper-a")
    with pytest.raises(InvalidParameterError, match=r"^k:"):
        AdaptiveController(ctx, k=k)


@pytest.mark.parametrize("gamma", [0.0, -1.0, (1.0, 0.0, 1.0), (1.0, 2.0), np.inf, (1.0,) * 6])
def test_gamma_validation_names_gamma(gamma: object) -> None:
    ctx = make_context("paper-a")
    with pytest.raises(InvalidParameterError, match=r"^gamma:"):
        AdaptiveController(ctx, gamma=gamma)


def test_other_parameter_validation() -> None:
    ctx = make_context("paper-a")
    for kwargs, name in [({"w_max": 0.0}, "w_max"), ({"w_max": -2.0}, "w_max"), ({"eps": 0.0}, "eps"),
                         ({"w0": 100.0}, "w0"), ({"w0": (1.0, 2.0)}, "w0")]:
        with pytest.raises(InvalidParameterError, match=rf"^{name}:"):
            AdaptiveController(ctx, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError, match="paper_settings"):
        AdaptiveController.paper_settings(make_context("constant"))
    with pytest.raises(InvalidParameterError, match="observation"):
        AdaptiveController(ctx).predict(np.zeros((4, 3)))
    with pytest.raises(InvalidParameterError, match="env"):
        AdaptiveController(object())


def test_per_estimate_gamma_and_w0_layout() -> None:
    """(n + E,) vectors: n self estimates then E edge estimates in directed-edge order."""
    sc = ce.make_scenario("paper-a")
    w0 = np.array([0.1, 0.2, 0.3, 1.0, 2.0, 3.0, 4.0])  # w_1..3, w_12, w_21, w_23, w_32
    ctl = AdaptiveController(make_context(sc), w0=w0, gamma=np.arange(1.0, 8.0))
    ctl.reset()
    ctl.predict(_obs(sc, np.zeros(3), np.zeros(3)))  # zero regressors: estimates unchanged
    est = ctl.estimates()
    np.testing.assert_array_equal(est["w_self"][0], w0[:3])
    np.testing.assert_array_equal(est["w_edge"][0], w0[3:])
    # one Euler step with x = (1, 2, 3), e = (1, 1, 1): dw_12 = gamma_12 x_2 e_1 dt, etc.
    ctl = AdaptiveController(make_context(sc), gamma=np.arange(1.0, 8.0), w_max=100.0)
    x = np.array([1.0, 2.0, 3.0])
    ctl.predict(_obs(sc, x, x - 1.0))
    est = ctl.estimates()
    dt = 0.01
    np.testing.assert_allclose(est["w_self"][0], np.array([1.0, 2.0, 3.0]) * x * dt)
    x_nbr = np.array([2.0, 1.0, 3.0, 2.0])  # x_j of edges 12, 21, 23, 32
    np.testing.assert_allclose(est["w_edge"][0], np.array([4.0, 5.0, 6.0, 7.0]) * x_nbr * dt)


def test_controller_reused_after_simulate_on_the_pettingzoo_env() -> None:
    """simulate binds its own core for the run only (attach/detach): the same controller then
    works on an env with another batch size and step, and reset() restores w0."""
    env = ce.parallel_env("paper-b", dt=0.02, max_cycles=50)
    ctl = AdaptiveController.paper_settings(env)
    simulate_batch(env.scenario, ctl, horizon=1.0, dt=0.01, seeds=[0, 1, 2])
    assert ctl.core is env.core and ctl.dt == 0.02
    obs, _ = env.reset(seed=0)
    ctl.reset()
    acts = ctl.act(obs)
    assert ctl.w_self.shape == (1, 3) and set(acts) == set(env.possible_agents)
    np.testing.assert_array_equal(ctl.w_self, 0.0)  # e = 0 at t = 0: the first update is zero
    obs, *_ = env.step(acts)
    ctl.act(obs)
    o = np.stack([obs[a] for a in env.possible_agents]).astype(np.float64)
    # second Euler step, with the env's dt = 0.02: w_i = gamma dt x_i e_i
    np.testing.assert_allclose(ctl.w_self[0], 5.0 * 0.02 * o[:, 0] * o[:, 2], rtol=1e-12)
    assert np.abs(ctl.w_self).max() > 0


# ---------------------------------------------------------------------------- the numba backend
needs_numba = pytest.mark.skipif(not ce.backends.numba_available(), reason="numba not installed or disabled")


def _random_rows(ob: ce.LocalObservation, b: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    """Observation rows ``(b n, S)`` of the layout, random values, the mask 0/1 at random on the
    live slots (lost links) and 0 on the padded ones (their x_nbr left random: never read)."""
    g = ob.graph
    rows = rng.normal(0.0, scale, (b, g.n, ob.size))
    live = g.neighbor_table >= 0
    rows[:, :, ob.slices["mask"]] = (rng.random((b, g.n, g.max_degree)) < 0.8) & live
    return rows.reshape(b * g.n, ob.size)


@needs_numba
@given(family=st.sampled_from(["ring", "star", "complete", "small-world", "erdos-renyi"]),
       n=st.integers(3, 12), b=st.integers(1, 4), seed=st.integers(0, 2**16),
       scale=st.sampled_from([0.1, 3.0, 30.0]), gamma=st.sampled_from([0.5, 50.0, 5000.0]))
def test_numba_backend_is_the_numpy_law(family: str, n: int, b: int, seed: int, scale: float,
                                        gamma: float) -> None:
    """The compiled law and the numpy reference give the same actions and estimates (to round-off)
    over ten steps of random float64 and float32 observations with lost links and episode
    restarts, from initial estimates anywhere in [-w_max, w_max]: large observations and learning
    rates drive the estimates onto the projection's boundary layer and the clip (checked: the
    clip is reached)."""
    rng = np.random.default_rng(seed)
    ctx = make_context(ce.make_scenario("constant", graph=family, n_agents=n, graph_seed=seed % 7))
    g = ctx.scenario.graph
    w_max = rng.uniform(0.5, 2.0, g.n + g.num_directed_edges)
    w0 = w_max * rng.uniform(-1.0, 1.0, w_max.size)
    k = rng.uniform(0, 3, g.n) + 0.1
    ctrls = {be: AdaptiveController(ctx, k=k, gamma=gamma, w_max=w_max, w0=w0, backend=be)
             for be in ("numpy", "numba")}
    for c in ctrls.values():
        c.reset()
    bound = 0
    for step in range(10):
        rows = _random_rows(ctx.observation_builder, b, rng, scale)
        if step % 2:
            rows = rows.astype(np.float32)  # the envs' observations: read as they are, widened
        starts = rng.random(b * g.n) < 0.1 if step else None
        out = {be: c.predict(rows, episode_start=starts)[0] for be, c in ctrls.items()}
        np.testing.assert_allclose(out["numba"], out["numpy"], rtol=1e-12, atol=1e-15)
        for name in ("w_self", "w_nbr"):
            np.testing.assert_allclose(getattr(ctrls["numba"], name), getattr(ctrls["numpy"], name),
                                       rtol=1e-12, atol=1e-15)
        w = ctrls["numpy"]
        bound += int(np.sum(np.abs(w.w_self) == w.w_max_self) + np.sum(np.abs(w.w_nbr) == w.w_max_nbr))
    if gamma >= 50.0 and scale >= 3.0:
        assert bound > 0  # the clip was reached (and so the projection's layer crossed)


@needs_numba
def test_numba_backend_through_the_projection_layer() -> None:
    """Estimates inside the layer ``w_max / sqrt(1 + eps) < |w| < w_max`` pushed outward: the
    projection scales the update down (``Proj != y``) and both backends agree bit for bit."""
    ctx = make_context("paper-a")
    g = ctx.scenario.graph
    w_max, eps = 1.0, 0.1
    w0 = np.full(g.n + g.num_directed_edges, 0.98)  # in the layer (inner radius 0.953)
    ob = ctx.observation_builder
    rows = np.zeros((g.n, ob.size))
    rows[:, ob.slices["x"]] = 1.0
    rows[:, ob.slices["e"]] = 1.0  # y_self = x e = 1 > 0: outward for w = +0.98
    rows[:, ob.slices["x_nbr"]] = 1.0
    rows[:, ob.slices["mask"]] = g.neighbor_table >= 0
    out = {}
    for be in ("numpy", "numba"):
        c = AdaptiveController(ctx, gamma=1.0, w_max=w_max, eps=eps, w0=w0, backend=be)
        c.reset()
        out[be] = (c.predict(rows)[0], c.w_self.copy(), c.w_nbr.copy())
    step_free = 0.98 + ctx.dt * 1.0  # what the update would be without the projection
    assert np.all(out["numpy"][1] < step_free) and np.all(out["numpy"][1] > 0.98)
    for got, want in zip(out["numba"], out["numpy"], strict=True):
        np.testing.assert_array_equal(got, want)


def test_backend_is_validated() -> None:
    ctx = make_context("paper-a")
    with pytest.raises(InvalidParameterError, match="backend: must be one of"):
        AdaptiveController(ctx, backend="fast")
    assert AdaptiveController(ctx, backend="numpy").backend == "numpy"
    assert AdaptiveController(ctx).backend == ("numba" if ce.backends.numba_available() else "numpy")
