"""Link failures: the core hook against expm / solve_ivp, the link processes' statistics, the
observation mask, the per-episode link statistics against networkx, and the controllers."""

from __future__ import annotations

import itertools
from typing import Any

import networkx as nx
import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from baselines import AdaptiveController, OracleController, make_context
from consensus_env.backends import numba_available
from consensus_env.coefficients import CoefficientSample
from consensus_env.core import ConsensusCore
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph, make_graph
from consensus_env.links import LinkProcess
from consensus_env.scenarios import make_scenario
from consensus_env.simulate import simulate, simulate_batch

BACKENDS = ["numpy", *(["numba"] if numba_available() else [])]


def constant_sample(alpha: np.ndarray, beta: np.ndarray) -> CoefficientSample:
    z = np.zeros(0)
    return CoefficientSample(alpha, beta, z, z, np.zeros((alpha.size, 0)), np.zeros((beta.size, 0)))


def dense_a(graph: Graph, alpha: np.ndarray, beta: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """A = -diag(alpha) + [beta_ij], written by hand; ``up (E,)`` zeroes the lost directed edges."""
    a = np.diag(-alpha.astype(float))
    for k in range(graph.num_directed_edges):
        if up is None or up[k]:
            a[graph.row[k], graph.col[k]] += beta[k]
    return a


def zoh(a: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n], m[:n, n:] = a * dt, np.eye(n) * dt
    em = scipy.linalg.expm(m)
    return em[:n, :n], em[:n, n:]


def laplacian(graph: Graph) -> np.ndarray:
    return nx.laplacian_matrix(graph.to_networkx(), nodelist=range(graph.n)).toarray().astype(float)


def process_of(env: ConsensusGymEnv) -> LinkProcess:
    cond = env._engine.conditions
    assert cond is not None and cond.links is not None
    return cond.links


# ---------------------------------------------------------------------------- the core hook
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kernel", ["dense", "sparse"])
def test_lost_directed_edge_is_beta_zero_for_that_pair_only(backend: str, kernel: str) -> None:
    """Row 1 loses the directed edge k0 (i <- j): its plant follows expm of A with beta_ij = 0
    and nothing else changed; row 0 (all up) follows the full A; the reference keeps L."""
    g = make_graph("ring", 5)
    rng = np.random.default_rng(0)
    n, e = g.n, g.num_directed_edges
    alpha, beta = rng.uniform(1.0, 2.0, n), rng.uniform(0.5, 1.5, e)
    dt, steps, k0 = 0.02, 40, 3
    core = ConsensusCore(g, batch_size=2, dt=dt, method="rk4", kernel=kernel, substeps=8, backend=backend)
    x0 = rng.uniform(-1, 1, n)
    core.reset_rows(np.arange(2), np.stack([x0, x0]), [constant_sample(alpha, beta)] * 2)
    up = np.ones((2, e))
    up[1, k0] = 0.0
    core.set_link_state(up)
    us = rng.uniform(-1, 1, (steps, n))
    for u in us:
        core.step(np.stack([u, u]))
    lost = np.ones(e, dtype=bool)
    lost[k0] = False
    expected = {}
    for row, mask in ((0, None), (1, lost)):
        phi, gam = zoh(dense_a(g, alpha, beta, mask), dt)
        x = x0.copy()
        for u in us:
            x = phi @ x + gam @ u
        expected[row] = x
        np.testing.assert_allclose(core.x[row], x, rtol=0, atol=1e-10)
    assert np.max(np.abs(expected[0] - expected[1])) > 1e-3  # the lost edge mattered
    psi = scipy.linalg.expm(-laplacian(g) * dt * steps)
    np.testing.assert_allclose(core.r, np.stack([psi @ x0] * 2), atol=1e-10)
    # exactly beta_ij = 0: bit for bit the trajectory of a sample with that beta set to 0
    beta0 = beta.copy()
    beta0[k0] = 0.0
    ref = ConsensusCore(g, batch_size=1, dt=dt, method="rk4", kernel=kernel, substeps=8, backend=backend)
    ref.reset_rows(np.array([0]), x0[None], [constant_sample(alpha, beta0)])
    for u in us:
        ref.step(u[None])
    assert np.array_equal(ref.x[0], core.x[1]) and np.array_equal(ref.r[0], core.r[1])
    _, b_now = core.coefficients()
    assert b_now[1, k0] == 0.0 and np.array_equal(np.delete(b_now[1], k0), np.delete(beta, k0))
    assert np.array_equal(b_now[0], beta)


@pytest.mark.parametrize("backend", BACKENDS)
def test_all_up_mask_is_bit_identical_to_no_mask(backend: str) -> None:
    sc = make_scenario("time-varying", n_agents=6)
    cores = [ConsensusCore(sc.graph, batch_size=3, dt=0.05, xi=sc.xi_array(), variation=sc.variation,
                           amplitude=sc.amplitude, method="rk4", backend=backend) for _ in range(2)]
    draws = [sc.sample(np.random.default_rng(s)) for s in range(3)]
    for c in cores:
        c.reset_rows(np.arange(3), np.stack([d[0] for d in draws]), [d[1] for d in draws])
    cores[1].set_link_state(np.ones((3, sc.graph.num_directed_edges)))
    u = np.random.default_rng(1).uniform(-1, 1, (20, 3, 6))
    for k in range(20):
        for c in cores:
            c.step(u[k])
    assert np.array_equal(cores[0].x, cores[1].x) and np.array_equal(cores[0].r, cores[1].r)


def test_time_varying_link_switch_against_solve_ivp() -> None:
    """Sinusoidal coefficients; the undirected link {i, j} drops for steps 10..24 (both beta_ij
    and beta_ji zero), then comes back; the documented plant integrated by solve_ivp."""
    g = make_graph("ring", 4)
    n, e = g.n, g.num_directed_edges
    rng = np.random.default_rng(5)
    amp, omega = 0.3, 2.0
    abar, bbar = rng.uniform(1, 2, n), rng.uniform(0.5, 1.5, e)
    pa, pb = rng.uniform(0, 2 * np.pi, (n, 1)), rng.uniform(0, 2 * np.pi, (e, 1))
    sample = CoefficientSample(abar, bbar, np.array([omega]), np.array([1.0]), pa, pb)
    dt, steps = 0.05, 36
    core = ConsensusCore(g, batch_size=1, dt=dt, variation="sinusoidal", amplitude=amp, method="rk4",
                         substeps=10)
    x0 = rng.uniform(-1, 1, n)
    core.reset_rows(np.array([0]), x0[None], [sample])
    pair = np.flatnonzero(g.undirected_index == 1)  # both directions of undirected edge 1
    assert pair.size == 2 and g.row[pair[0]] == g.col[pair[1]]
    us = rng.uniform(-1, 1, (steps, n))
    x = x0.copy()
    for k in range(steps):
        up = np.ones(e)
        if 10 <= k < 25:
            up[pair] = 0.0
        core.set_link_state(up[None])
        t0 = k * dt

        def rhs(t: float, y: np.ndarray, up: np.ndarray = up, u: np.ndarray = us[k]) -> np.ndarray:
            a = abar * (1 + amp * np.sin(omega * t + pa[:, 0]))
            b = bbar * (1 + amp * np.sin(omega * t + pb[:, 0])) * up
            out = -a * y + u
            for kk in range(e):
                out[g.row[kk]] += b[kk] * y[g.col[kk]]
            return out

        x = solve_ivp(rhs, (t0, t0 + dt), x, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        core.step(us[k][None])
        np.testing.assert_allclose(core.x[0], x, rtol=0, atol=1e-9)


def test_exact_method_refuses_link_switching() -> None:
    g = make_graph("ring", 4)
    core = ConsensusCore(g, batch_size=1, dt=0.01, method="exact")
    with pytest.raises(InvalidParameterError, match="exact"):
        core.set_link_state(np.ones((1, g.num_directed_edges)))
    rk = ConsensusCore(g, batch_size=1, dt=0.01, method="rk4")
    with pytest.raises(InvalidParameterError, match="link_up"):
        rk.set_link_state(np.ones((2, g.num_directed_edges)))
    with pytest.raises(InvalidParameterError, match="link_up"):
        rk.set_link_state(np.full((1, g.num_directed_edges), 2.0))
    with pytest.raises(InvalidParameterError, match="method"):
        ConsensusGymEnv("constant", n_agents=4, link_model="bernoulli", method="exact")
    assert ConsensusGymEnv("constant", n_agents=4, link_model="bernoulli").core.method == "rk4"


# ---------------------------------------------------------------------------- process statistics
def run_process(proc: LinkProcess, steps: int, seed: int) -> np.ndarray:
    """States ``(steps, B, m)`` of the steps 0..steps-1."""
    rngs = [np.random.default_rng([seed, b]) for b in range(proc.batch_size)]
    rows = np.arange(proc.batch_size)
    proc.reset_rows(rows, rngs)
    out = np.empty((steps, proc.batch_size, proc.graph.m), dtype=bool)
    for k in range(steps):
        out[k] = proc.up
        proc.advance(rows, rngs)
    return out


def run_lengths(series: np.ndarray, value: bool) -> np.ndarray:
    """Lengths of the complete runs of ``value`` in each column of ``series (T, L)`` (the first
    and last run of each column are censored and dropped)."""
    lengths: list[int] = []
    for col in series.T:
        change = np.flatnonzero(np.diff(col.astype(np.int8))) + 1
        bounds = np.concatenate([[0], change, [col.size]])
        for a, b in itertools.pairwise(bounds[1:-1]):
            if col[a] == value:
                lengths.append(b - a)
    return np.asarray(lengths, dtype=float)


def check_geometric(lengths: np.ndarray, p_end: float) -> None:
    """Mean of geometric run lengths (``P(end) = p_end`` per step): ``1 / p_end`` within 4.5 se."""
    mean, sd = 1.0 / p_end, np.sqrt(1.0 - p_end) / p_end
    assert lengths.size > 1000
    assert abs(lengths.mean() - mean) < 4.5 * sd / np.sqrt(lengths.size), (lengths.mean(), mean)


def test_bernoulli_up_fraction_and_run_lengths() -> None:
    g = make_graph("ring", 10)
    p = 0.3
    states = run_process(LinkProcess(g, batch_size=4, dt=0.01, model="bernoulli", drop_prob=p), 4000, 1)
    flat = states.reshape(states.shape[0], -1)
    frac = flat.mean()
    assert abs(frac - (1 - p)) < 4.5 * np.sqrt(p * (1 - p) / flat.size)
    check_geometric(run_lengths(flat, True), p)  # an up run ends when the link drops
    check_geometric(run_lengths(flat, False), 1 - p)
    # independent over steps: lag-1 correlation ~ 0
    a, b = flat[:-1].ravel().astype(float), flat[1:].ravel().astype(float)
    assert abs(np.corrcoef(a, b)[0, 1]) < 4.5 / np.sqrt(a.size)


def test_markov_up_fraction_and_mean_dwell_times_in_seconds() -> None:
    g = make_graph("ring", 10)
    dt, t_up, t_down = 0.01, 0.2, 0.05  # per step: fail 0.05, recover 0.2
    proc = LinkProcess(g, batch_size=4, dt=dt, model="markov", mean_up=t_up, mean_down=t_down)
    states = run_process(proc, 5000, 2)
    flat = states.reshape(states.shape[0], -1)
    pi = t_up / (t_up + t_down)
    rho = 1 - dt / t_up - dt / t_down  # lag-1 autocorrelation of the chain
    se = np.sqrt(pi * (1 - pi) * (1 + rho) / (1 - rho) / flat.size)
    assert abs(flat.mean() - pi) < 4.5 * se
    up_runs, down_runs = run_lengths(flat, True), run_lengths(flat, False)
    check_geometric(up_runs, dt / t_up)
    check_geometric(down_runs, dt / t_down)
    # in seconds: mean dwell times T_u and T_d
    assert abs(up_runs.mean() * dt - t_up) < 0.1 * t_up and abs(down_runs.mean() * dt - t_down) < 0.1 * t_down


def test_markov_starts_in_its_stationary_law() -> None:
    g = make_graph("ring", 10)
    proc = LinkProcess(g, batch_size=3000, dt=0.01, model="markov", mean_up=0.3, mean_down=0.1)
    proc.reset_rows(np.arange(3000), [np.random.default_rng([7, b]) for b in range(3000)])
    pi = 0.75
    assert abs(proc.up.mean() - pi) < 4.5 * np.sqrt(pi * (1 - pi) / proc.up.size)


def test_process_validation() -> None:
    g = make_graph("ring", 4)
    with pytest.raises(InvalidParameterError, match="link_mean_up"):
        LinkProcess(g, batch_size=1, dt=0.1, model="markov", mean_up=0.05, mean_down=1.0)
    with pytest.raises(InvalidParameterError, match="link_drop_prob"):
        make_scenario("constant", link_model="bernoulli", link_drop_prob=1.5)
    with pytest.raises(InvalidParameterError, match="link_model"):
        make_scenario("constant", link_model="flaky")
    with pytest.raises(InvalidParameterError, match="link_schedule"):
        make_scenario("constant", link_model="schedule")
    with pytest.raises(InvalidParameterError, match="not an edge of the designed graph"):
        make_scenario("constant", n_agents=4, link_model="schedule", link_schedule=[[(0, 2)]])
    with pytest.raises(InvalidParameterError, match="link_mean_down"):  # the env checks the rates vs dt
        ConsensusGymEnv("constant", n_agents=4, dt=0.1, link_model="markov", link_mean_down=0.01)
    with pytest.raises(InvalidParameterError, match="link_schedule"):  # an inherited schedule, new graph
        make_scenario("constant", n_agents=4, link_model="schedule", link_schedule=[[(0, 3)]]).replace(
            n_agents=5)


def test_schedule_switches_every_period_and_its_lambda2() -> None:
    g = make_graph("ring", 6)
    edges = [tuple(e) for e in g.edges.tolist()]
    sched = (tuple(edges[:3]), tuple(edges), tuple(edges[::2]))
    dt, period = 0.01, 0.05  # 5 steps per graph
    proc = LinkProcess(g, batch_size=2, dt=dt, model="schedule", schedule=sched, period=period)
    states = run_process(proc, 40, 0)
    for k in range(40):
        want = set(sched[(k // 5) % 3])
        got = {edges[i] for i in np.flatnonzero(states[k, 1])}
        assert got == want, k
    assert np.array_equal(states[:, 0], states[:, 1])  # deterministic
    # lambda2 of each scheduled graph against networkx
    for i, s in enumerate(sched):
        h = nx.Graph()
        h.add_nodes_from(range(6))
        h.add_edges_from(s)
        lap = nx.laplacian_matrix(h, nodelist=range(6)).toarray().astype(float)
        lam = np.sort(np.linalg.eigvalsh(lap))[1]
        assert proc._schedule_l2[i] == pytest.approx(max(lam, 0.0) if nx.is_connected(h) else 0.0, abs=1e-12)


def test_lambda2_cache_overflow_keeps_values_right(monkeypatch: pytest.MonkeyPatch) -> None:
    import consensus_env.links as links_mod

    monkeypatch.setattr(links_mod, "_CACHE_SIZE", 5)
    g = make_graph("small-world", 12)
    proc = LinkProcess(g, batch_size=3, dt=0.01, model="bernoulli", drop_prob=0.2)
    rngs = [np.random.default_rng([1, b]) for b in range(3)]
    proc.reset_rows(np.arange(3), rngs)
    for _ in range(30):
        proc.advance(np.arange(3), rngs)
        for b in range(3):
            h = nx.Graph()
            h.add_nodes_from(range(g.n))
            h.add_edges_from(map(tuple, g.edges[proc.up[b]].tolist()))
            want = np.sort(nx.laplacian_spectrum(h))[1] if nx.is_connected(h) else 0.0
            assert proc.lambda2[b] == pytest.approx(want, abs=1e-9)
        assert len(proc._cache) <= 5


def test_episode_link_stats_against_networkx() -> None:
    env = ConsensusGymEnv("constant", graph="small-world", n_agents=12, link_model="markov",
                          link_mean_up=0.1, link_mean_down=0.05, max_cycles=80, dt=0.01)
    env.reset(seed=4)
    links = process_of(env)
    g = env.scenario.graph
    connected, lam2 = [], []
    info: dict[str, Any] = {}
    rng = np.random.default_rng(0)
    for _ in range(60):
        h = nx.Graph()
        h.add_nodes_from(range(g.n))
        h.add_edges_from(map(tuple, g.edges[links.up[0]].tolist()))
        connected.append(nx.is_connected(h))
        lap = nx.laplacian_matrix(h, nodelist=range(g.n)).toarray().astype(float)
        lam2.append(np.sort(np.linalg.eigvalsh(lap))[1] if connected[-1] else 0.0)
        _, _, _, _, info = env.step(rng.uniform(-1, 1, g.n))
    assert 0 < np.mean(connected) < 1  # the test exercises both
    assert info["link_connected_fraction"] == pytest.approx(np.mean(connected), abs=1e-12)
    assert info["link_mean_lambda2"] == pytest.approx(np.mean(lam2), abs=1e-9)


# ---------------------------------------------------------------------------- env: plant and observation
def test_dropped_link_removes_its_coupling_and_observation_slots_and_nothing_else() -> None:
    env = ConsensusGymEnv("constant", graph="small-world", n_agents=10, link_model="bernoulli",
                          link_drop_prob=0.3, obs_dtype=np.float64, substeps=4, max_cycles=50)
    obs, _ = env.reset(seed=11)
    g, builder, sl = env.scenario.graph, env.observation_builder, env.obs_slices
    n, d = g.n, builder.max_degree
    rng = np.random.default_rng(3)
    seen_drop = 0
    for _ in range(15):
        up = process_of(env).up[0].copy()  # (m,) the state of the coming step
        up_dir = up[g.undirected_index]
        seen_drop += int((~up).sum())
        # plant: beta zero exactly on both directions of each lost link, the sample elsewhere
        _, beta = env.core.coefficients()
        assert np.all(beta[0][~up_dir] == 0.0)
        assert np.array_equal(beta[0][up_dir], env.core.coeffs.beta_bar[0][up_dir])
        # observation: exactly the lost slots differ from the full observation, and read 0
        full = builder.build(env.core.x, env.core.r).reshape(n, -1)
        o = obs.reshape(n, -1)
        lost = np.zeros((n, d), dtype=bool)
        lost[g.row[~up_dir], g.slot[~up_dir]] = True
        for name in ("x_nbr", "r_nbr", "mask"):
            assert np.all(o[:, sl[name]][lost] == 0.0)
            assert np.array_equal(o[:, sl[name]][~lost], full[:, sl[name]][~lost])
        others = np.ones(o.shape[1], dtype=bool)
        for name in ("x_nbr", "r_nbr", "mask"):
            others[sl[name]] = False
        assert np.array_equal(o[:, others], full[:, others])
        # one step of the plant: expm of A with the lost couplings removed
        a = rng.uniform(-1, 1, n)
        x_before = env.core.x[0].copy()
        alpha, beta_bar = env.core.coeffs.alpha_bar[0], env.core.coeffs.beta_bar[0]
        phi, gam = zoh(dense_a(g, alpha, beta_bar, up_dir), env.dt)
        obs, *_ = env.step(a)
        np.testing.assert_allclose(env.core.x[0], phi @ x_before + gam @ (env.u_max * a), atol=1e-10)
    assert seen_drop > 5


def test_features_off_take_the_plain_path_and_a_never_failing_process_changes_nothing() -> None:
    plain = ConsensusGymEnv("constant", n_agents=6, max_cycles=30)
    assert plain._engine.conditions is None and plain.core.link_up is None
    kw: dict[str, Any] = {"n_agents": 6, "max_cycles": 30, "method": "rk4", "obs_dtype": np.float64}
    envs = [ConsensusGymEnv("constant", **kw),
            ConsensusGymEnv("constant", link_model="bernoulli", link_drop_prob=0.0, **kw),
            ConsensusGymEnv("constant", link_model="markov", link_mean_up=1e9, link_mean_down=1.0, **kw)]
    outs = [e.reset(seed=2) for e in envs]
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1.2, 1.2, 6)
        step = [e.step(a) for e in envs]
        for (o, r, te, tr, info), e in zip(step[1:], envs[1:], strict=True):
            assert np.array_equal(o, step[0][0]) and r == step[0][1] and (te, tr) == step[0][2:4]
            assert np.array_equal(e.core.x, envs[0].core.x)
            assert {k: v for k, v in info.items() if not k.startswith("link_")} == step[0][4]
            assert info["link_connected_fraction"] == 1.0
            assert info["link_mean_lambda2"] == pytest.approx(e.scenario.graph.lambda2)
    assert np.array_equal(outs[0][0], outs[1][0])


def test_simulate_runs_links_through_the_same_path_and_rows_match_single_runs() -> None:
    sc = make_scenario("constant", n_agents=8, link_model="markov", link_mean_up=0.1, link_mean_down=0.05)
    ctx = make_context(sc, dt=0.01)
    batch = simulate_batch(sc, AdaptiveController(ctx, k=5.0), horizon=0.5, dt=0.01, seeds=[3, 4])
    single = simulate(sc, AdaptiveController(ctx, k=5.0), horizon=0.5, dt=0.01, seed=4)
    assert np.array_equal(batch.x[:, 1], single.x) and np.array_equal(batch.u[:, 1], single.u)
    m = batch.metrics()
    assert m["link_connected_fraction"][1] == single.metrics()["link_connected_fraction"]
    assert single.links is not None and 0 < single.links["up_fraction"].mean() < 1
    # the same instance without failures differs (the failures reached the plant)
    clean = simulate(sc.replace(link_model="none"), AdaptiveController(ctx, k=5.0), horizon=0.5, dt=0.01,
                     seed=4, method="rk4")
    assert np.array_equal(clean.x[0], single.x[0]) and not np.allclose(clean.x[-1], single.x[-1])


# ---------------------------------------------------------------------------- controllers
def test_adaptive_never_reads_a_dropped_neighbour_and_freezes_its_estimate() -> None:
    env = ConsensusGymEnv("constant", graph="small-world", n_agents=10, link_model="markov",
                          link_mean_up=0.1, link_mean_down=0.1, obs_dtype=np.float64, max_cycles=200)
    obs, _ = env.reset(seed=1)
    g, sl = env.scenario.graph, env.obs_slices
    ctl, twin = AdaptiveController(env, k=5.0, gamma=20.0), AdaptiveController(env, k=5.0, gamma=20.0)
    ctl.reset()
    twin.reset()
    garbage = np.random.default_rng(9)
    frozen_checked = moved = 0
    for _ in range(120):
        o = obs.reshape(g.n, -1)
        mask = o[:, sl["mask"]]
        dirty = o.copy()
        lost = (mask == 0) & (g.neighbor_table >= 0)
        dirty[:, sl["x_nbr"]][lost] = garbage.uniform(-50, 50, int(lost.sum()))
        dirty[:, sl["r_nbr"]][lost] = garbage.uniform(-50, 50, int(lost.sum()))
        before = ctl.estimates()["w_edge"][0] if ctl.w_nbr.shape[0] else np.zeros(g.num_directed_edges)
        a, _ = ctl.predict(o)
        a2, _ = twin.predict(dirty)
        assert np.array_equal(a, a2)  # garbage in a dropped slot is never read
        after = ctl.estimates()["w_edge"][0]
        assert np.array_equal(after, twin.estimates()["w_edge"][0])
        lost_dir = mask[g.row, g.slot] == 0  # (E,) directed edges down during this step
        assert np.array_equal(after[lost_dir], before[lost_dir])  # frozen
        frozen_checked += int(lost_dir.sum())
        moved += int(np.sum(after[~lost_dir] != before[~lost_dir]))
        obs, *_ = env.step(a.reshape(-1))
    assert frozen_checked > 50 and moved > 50


def test_oracle_reads_the_instantaneous_coupling_and_tracks_under_failures() -> None:
    sc = make_scenario("constant", n_agents=6, link_model="bernoulli", link_drop_prob=0.3, u_max=1e3)
    ctx = make_context(sc, dt=0.01)
    traj = simulate(sc, OracleController(ctx), horizon=1.0, dt=0.01, seed=0)
    assert np.max(np.abs(traj.x - traj.r)) < 1e-8  # privileged: cancels the coupling that acts
    zero = simulate(sc, None, horizon=1.0, dt=0.01, seed=0)
    assert np.max(np.abs(zero.x - zero.r)) > 1e-2


def test_lambda2_in_chunks_equals_lambda2_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """The connectivity check builds its dense Laplacians a few at a time (bounded memory); the
    values do not depend on the chunk size, and match networkx's algebraic connectivity."""
    from consensus_env import links

    g = make_graph("ring", 40)
    up = np.random.default_rng(0).random((30, g.m)) < 0.95
    whole = links.lambda2_of(g, up)
    monkeypatch.setattr(links, "_LAPLACIAN_BYTES", 8 * 40 * 40 * 7)  # 7 Laplacians at a time
    np.testing.assert_array_equal(links.lambda2_of(g, up), whole)
    for k in (0, 7, 29):
        sub = nx.Graph([tuple(e) for e, u in zip(g.edges.tolist(), up[k], strict=True) if u])
        sub.add_nodes_from(range(40))
        expected = nx.algebraic_connectivity(sub, method="tracemin_lu") if nx.is_connected(sub) else 0.0
        assert whole[k] == pytest.approx(expected, abs=1e-8)


def test_schedule_period_far_below_dt_is_refused_and_just_above_is_exact() -> None:
    g = make_graph("ring", 4)
    schedule = [((0, 1), (1, 2)), ((2, 3), (0, 3)), ((0, 1),)]
    with pytest.raises(InvalidParameterError, match=r"link_schedule_period: 1e-300 s is too short for dt="):
        LinkProcess(g, batch_size=1, dt=0.01, model="schedule", schedule=schedule, period=1e-300)
    period = 0.01 / 2**40  # 2**40 switches per step: still an exact index
    lp = LinkProcess(g, batch_size=1, dt=0.01, model="schedule", schedule=schedule, period=period)
    lp.reset_rows(np.arange(1), [np.random.default_rng(0)])
    rng = [np.random.default_rng(0)]
    for k in range(1, 6):
        lp.advance(np.arange(1), rng)
        expected = int(np.floor(k * 0.01 / period + 1e-9)) % 3  # Python ints: no overflow
        np.testing.assert_array_equal(lp.up[0], schedule_mask_of(g, schedule[expected]))


def schedule_mask_of(g: Graph, edges: tuple[tuple[int, int], ...]) -> np.ndarray:
    return np.array([tuple(e) in set(edges) for e in g.edges.tolist()])


def test_markov_stationary_law_with_huge_mean_times() -> None:
    g = make_graph("ring", 4)
    lp = LinkProcess(g, batch_size=1, dt=0.01, model="markov", mean_up=1e308, mean_down=1e308)
    assert lp.stationary_up == 0.5  # T_u / (T_u + T_d) without the overflowing sum
    with pytest.raises(InvalidParameterError, match=r"link_mean_up, link_mean_down: their sum"):
        make_scenario("constant", link_model="markov", link_mean_up=1e308, link_mean_down=1e308)
