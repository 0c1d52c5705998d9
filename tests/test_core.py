"""The batched core against independent truth: expm, solve_ivp (DOP853) and closed forms."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import networkx as nx
import numpy as np
import pytest
import scipy.linalg
from conftest import PAPER, PAPER_X0, dense_plant, paper_matrix
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from consensus_env.coefficients import CoefficientBatch, CoefficientSample, sample_coefficients
from consensus_env.core import ConsensusCore, make_core
from consensus_env.dynamics import coupling, plant_matrix, plant_rhs, reference_rhs
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import Graph, make_graph
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario, make_scenario

LINE3 = make_graph("line", 3)


def constant_sample(alpha: object, beta: object) -> CoefficientSample:
    z = np.zeros(0)
    a = np.asarray(alpha, dtype=float)
    b = np.asarray(beta, dtype=float)
    return CoefficientSample(a, b, z, z, np.zeros((a.size, 0)), np.zeros((b.size, 0)))


def core_for(sc: Scenario, batch: int = 1, **kw: Any) -> ConsensusCore:
    """A core built from a scenario the way the env engine (and so simulate) does."""
    return make_core(sc, batch, kw.pop("dt", 0.01), **kw)


def reset_from_seeds(core: ConsensusCore, sc: Scenario, seeds: list[int]) -> None:
    for i, s in enumerate(seeds):
        x0, c = sc.sample(np.random.default_rng(s))
        core.reset_rows(np.array([i]), x0[None], [c])


def run(core: ConsensusCore, steps: int, u: np.ndarray | None = None) -> None:
    u = np.zeros_like(core.x) if u is None else u
    for _ in range(steps):
        core.step(u)


def independent_rhs(graph: Graph, c: CoefficientSample, amplitude: float,
                    u: np.ndarray) -> Callable[[float, np.ndarray], np.ndarray]:
    """dx/dt of the documented time-varying plant, evaluated from the sampled phases by hand."""
    g = graph.to_networkx()

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        sa = np.sum(c.weight * np.sin(c.omega * t + c.phase_alpha), axis=1)
        sb = np.sum(c.weight * np.sin(c.omega * t + c.phase_beta), axis=1)
        a = dense_plant(g, c.alpha_bar * (1 + amplitude * sa), c.beta_bar * (1 + amplitude * sb))
        return a @ x + u

    return rhs


# ----------------------------------------------------------------------------- open loop, exact
def test_paper_cases_exact_vs_expm_in_one_batch() -> None:
    """All four cases as four rows of ONE exact core: rows with different coefficients."""
    core = ConsensusCore(LINE3, batch_size=4, dt=0.01, method="exact")
    cases = "abcd"
    core.reset_rows(np.arange(4), np.tile(PAPER_X0, (4, 1)), [constant_sample(*PAPER[k]) for k in cases])
    run(core, 1000)
    np.testing.assert_allclose(core.t, 10.0, rtol=1e-12)
    for i, k in enumerate(cases):
        exact = scipy.linalg.expm(paper_matrix(k) * 10.0) @ PAPER_X0
        rel = np.max(np.abs(core.x[i] - exact)) / np.max(np.abs(exact))
        assert rel <= 1e-9, (k, rel)
    assert not core.diverged.any()


def test_paper_d_growth_rate_matches_dominant_eigenvalue() -> None:
    core = ConsensusCore(LINE3, batch_size=1, dt=0.01, method="exact")
    core.reset_rows(np.array([0]), PAPER_X0[None], [constant_sample(*PAPER["d"])])
    run(core, 900)
    x9 = core.x[0].copy()
    run(core, 100)
    lam = np.max(np.linalg.eigvals(paper_matrix("d")).real)
    assert lam > 0.18  # case (d) diverges
    growth = np.log(np.linalg.norm(core.x[0]) / np.linalg.norm(x9))  # over one second
    assert growth == pytest.approx(lam, abs=1e-8)
    # and the direction is the dominant eigenvector
    w, v = np.linalg.eig(paper_matrix("d"))
    vec = np.real(v[:, np.argmax(w.real)])
    cos = abs(core.x[0] @ vec) / np.linalg.norm(core.x[0]) / np.linalg.norm(vec)
    assert cos == pytest.approx(1.0, abs=1e-7)


def test_paper_a_reaches_average_consensus_and_b_c_d_do_not() -> None:
    """Remark 1's qualitative claims, read off the exact core at t = 30."""
    core = ConsensusCore(LINE3, batch_size=4, dt=0.05, method="exact")
    core.reset_rows(np.arange(4), np.tile(PAPER_X0, (4, 1)), [constant_sample(*PAPER[k]) for k in "abcd"])
    run(core, 600)
    err = np.max(np.abs(core.x - 0.6), axis=1)
    assert err[0] < 1e-6
    assert np.all(err[1:] > 0.1)


@pytest.mark.parametrize("case", ["a", "b", "c", "d"])
def test_exact_zoh_with_constant_input(case: str) -> None:
    """x(t) with u held constant: against expm of the augmented system and solve_ivp."""
    u = np.array([0.3, -0.7, 0.2])
    core = ConsensusCore(LINE3, batch_size=1, dt=0.02, method="exact")
    core.reset_rows(np.array([0]), PAPER_X0[None], [constant_sample(*PAPER[case])])
    run(core, 250, u[None])  # T = 5
    a = paper_matrix(case)
    # d/dt [x; 1] = [[A, u], [0, 0]] [x; 1]
    aug = np.zeros((4, 4))
    aug[:3, :3], aug[:3, 3] = a, u
    truth = (scipy.linalg.expm(aug * 5.0) @ np.append(PAPER_X0, 1.0))[:3]
    np.testing.assert_allclose(core.x[0], truth, rtol=1e-10, atol=1e-12)
    ivp = solve_ivp(lambda t, x: a @ x + u, (0, 5.0), PAPER_X0, method="DOP853", rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(core.x[0], ivp.y[:, -1], rtol=1e-9, atol=1e-10)
    # the reference model does not see u
    lap = nx.laplacian_matrix(nx.path_graph(3)).toarray().astype(float)
    np.testing.assert_allclose(core.r[0], scipy.linalg.expm(-lap * 5.0) @ PAPER_X0, rtol=1e-12)


# ----------------------------------------------------------------------------- RK4, time-varying
def tv_case(variation: str) -> tuple[Scenario, np.ndarray, CoefficientSample]:
    sc = make_scenario("time-varying", graph="ring", n_agents=5, variation=variation, amplitude=0.6,
                       frequency=4.0)
    x0, c = sc.sample(np.random.default_rng(1))
    return sc, x0, c


@pytest.mark.parametrize("variation", ["sinusoidal", "smooth-random"])
@pytest.mark.parametrize("kernel", ["dense", "sparse"])
def test_rk4_time_varying_against_solve_ivp_and_order_four(variation: str, kernel: str) -> None:
    sc, x0, c = tv_case(variation)
    u = np.linspace(-0.3, 0.5, sc.n_agents)
    horizon = 2.0
    ref = solve_ivp(independent_rhs(sc.graph, c, sc.amplitude, u), (0.0, horizon), x0, method="DOP853",
                    rtol=1e-12, atol=1e-12).y[:, -1]
    errors = []
    for dt in (0.1, 0.05, 0.025):
        core = core_for(sc, dt=dt, kernel=kernel)
        assert core.method == "rk4"
        core.reset_rows(np.array([0]), x0[None], [c])
        run(core, round(horizon / dt), u[None])
        errors.append(np.max(np.abs(core.x[0] - ref)))
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert np.all((orders > 3.5) & (orders < 4.5)), orders  # once-per-step coefficients: order ~1
    assert errors[-1] < 1e-6


def test_rk4_evaluates_coefficients_at_stage_times(monkeypatch: pytest.MonkeyPatch) -> None:
    sc, x0, c = tv_case("sinusoidal")
    dt, substeps = 0.1, 2
    # the numpy reference path (the compiled kernel evaluates inside itself; test_kernels checks
    # it against this path to round-off, which a wrong stage time would break)
    core = core_for(sc, dt=dt, substeps=substeps, backend="numpy")
    core.reset_rows(np.array([0]), x0[None], [c])
    seen: list[float] = []
    original = CoefficientBatch.evaluate

    def spy(self: CoefficientBatch, t: Any, rows: Any = slice(None)) -> Any:
        seen.append(float(np.asarray(t)[0]))
        return original(self, t, rows)

    monkeypatch.setattr(CoefficientBatch, "evaluate", spy)
    core.step(np.zeros((1, sc.n_agents)))
    h = dt / substeps
    want = {round(s * h + f * h, 12) for s in range(substeps) for f in (0.0, 0.5, 1.0)}
    assert {round(v, 12) for v in seen} == want


def test_rk4_substeps_equal_smaller_steps() -> None:
    sc, x0, c = tv_case("smooth-random")
    a = core_for(sc, dt=0.1, substeps=4)
    b = core_for(sc, dt=0.025)
    for core in (a, b):
        core.reset_rows(np.array([0]), x0[None], [c])
    run(a, 10)
    run(b, 40)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-13, atol=1e-14)
    assert a.t[0] == pytest.approx(b.t[0])


def test_dense_and_sparse_kernels_agree_to_roundoff() -> None:
    sc = make_scenario("time-varying", graph="erdos-renyi", n_agents=12, variation="smooth-random",
                       amplitude=0.5, graph_params={"p": 0.4}, xi=None)
    xi = np.linspace(0.5, 2.0, sc.graph.m)
    outs = []
    for kernel in ("dense", "sparse"):
        core = ConsensusCore(sc.graph, batch_size=3, dt=0.02, xi=xi, variation=sc.variation,
                             amplitude=sc.amplitude, kernel=kernel)
        assert core.kernel == kernel
        reset_from_seeds(core, sc, [0, 1, 2])
        u = np.asarray(np.random.default_rng(0).normal(size=core.x.shape))
        run(core, 100, u)
        outs.append((core.x.copy(), core.r.copy()))
    np.testing.assert_allclose(outs[0][0], outs[1][0], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(outs[0][1], outs[1][1], rtol=1e-12, atol=1e-13)


def test_exact_and_rk4_agree_to_order_dt4_for_constant_coefficients() -> None:
    sc = make_scenario("constant", graph="small-world", n_agents=10)
    x0, c = sc.sample(np.random.default_rng(3))
    u = np.linspace(-1, 1, 10)[None]
    diffs = []
    for dt in (0.08, 0.04):
        cores = {m: core_for(sc, dt=dt, method=m) for m in ("exact", "rk4")}
        for core in cores.values():
            core.reset_rows(np.array([0]), x0[None], [c])
            run(core, round(4.0 / dt), u)
        diffs.append(np.max(np.abs(cores["exact"].x - cores["rk4"].x)))
        np.testing.assert_allclose(cores["exact"].r, cores["rk4"].r, rtol=1e-5)
    assert diffs[1] < 1e-5
    assert 3.5 < np.log2(diffs[0] / diffs[1]) < 4.5


@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_float32_runs_and_stays_close(method: str) -> None:
    sc = make_scenario("time-varying" if method == "rk4" else "constant", n_agents=8)
    res = {}
    for dtype in (np.float64, np.float32):
        core = core_for(sc, batch=2, dt=0.05, method=method, dtype=dtype)
        reset_from_seeds(core, sc, [4, 5])
        run(core, 200, np.full(core.x.shape, 0.1))
        assert core.x.dtype == dtype and core.r.dtype == dtype
        a, b = core.coefficients()
        assert a.dtype == dtype and b.dtype == dtype
        res[dtype] = core.x.astype(np.float64)
    np.testing.assert_allclose(res[np.float32], res[np.float64], rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- reference model
@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_reference_model_preserves_average_and_converges(weighted: bool, method: str) -> None:
    graph = make_graph("small-world", 12, seed=2)
    xi = np.random.default_rng(0).uniform(0.3, 3.0, graph.m) if weighted else None
    core = ConsensusCore(graph, batch_size=2, dt=0.05, xi=xi, method=method)
    x0 = np.random.default_rng(1).uniform(-2, 3, size=(2, 12))
    c = sample_coefficients(np.random.default_rng(2), graph, alpha=None, beta=None, alpha_range=(0.5, 1.5),
                            beta_range=(0.5, 1.5), antagonistic_fraction=0.0, variation="constant",
                            frequency=1.0)
    core.reset_rows(np.arange(2), x0, [c, c])
    g = nx.Graph()
    g.add_nodes_from(range(12))
    w = np.ones(graph.m) if xi is None else xi
    for (i, j), wk in zip(graph.edges.tolist(), w, strict=True):
        g.add_edge(i, j, weight=wk)
    lap = nx.laplacian_matrix(g, nodelist=range(12), weight="weight").toarray()
    lam2 = np.sort(np.linalg.eigvalsh(lap))[1]
    for k in range(1, 5):
        run(core, 50)
        np.testing.assert_allclose(core.r.mean(axis=1), x0.mean(axis=1), rtol=0, atol=1e-12)
        truth = (scipy.linalg.expm(-lap * 2.5 * k) @ x0.T).T
        np.testing.assert_allclose(core.r, truth, rtol=0, atol=1e-9 if method == "exact" else 1e-6)
    run(core, int(np.ceil(30.0 / lam2 / 0.05)))  # e^{-30}-close to the average
    np.testing.assert_allclose(core.r, np.repeat(x0.mean(axis=1, keepdims=True), 12, axis=1), atol=1e-9)


def test_pure_functions_against_dense_matrices() -> None:
    graph = make_graph("erdos-renyi", 9, seed=1, p=0.5)
    g = graph.to_networkx()
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(3, 9)), rng.normal(size=(3, 9))
    alpha, beta = rng.normal(size=(3, 9)), rng.normal(size=(3, graph.num_directed_edges))
    def nsum(v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return coupling(graph, v, w)

    for b in range(3):
        a = dense_plant(g, alpha[b], beta[b])
        np.testing.assert_allclose(plant_matrix(graph, alpha, beta)[b], a)
        np.testing.assert_allclose(plant_rhs(nsum, x, u, alpha, beta)[b], a @ x[b] + u[b], rtol=1e-12)
        np.testing.assert_allclose(coupling(graph, x, beta)[b], (a + np.diag(alpha[b])) @ x[b], rtol=1e-12)
    xi = rng.uniform(0.5, 2, graph.m)
    lap = np.zeros((9, 9))
    for (i, j), w in zip(graph.edges.tolist(), xi, strict=True):
        lap[i, j] -= w
        lap[j, i] -= w
        lap[i, i] += w
        lap[j, j] += w
    xi_dir = xi[graph.undirected_index]
    ref = reference_rhs(nsum, x, xi_dir, np.add.reduceat(xi_dir, graph.indptr[:-1]))
    np.testing.assert_allclose(ref, -(lap @ x.T).T, rtol=1e-12)


# ----------------------------------------------------------------------------- seeding
@pytest.mark.parametrize(("name", "kw"), [("constant", {}), ("time-varying", {}),
                                          ("time-varying", {"variation": "smooth-random"}),
                                          ("antagonistic", {"n_agents": 40})])
def test_batch_rows_equal_single_runs_bit_for_bit(name: str, kw: dict) -> None:
    sc = make_scenario(name, **kw)
    seeds = [20, 21, 22, 23]
    batch = core_for(sc, batch=4, dt=0.05)
    reset_from_seeds(batch, sc, seeds)
    together = core_for(sc, batch=4, dt=0.05)  # all rows in one reset_rows call
    draws = [sc.sample(np.random.default_rng(s)) for s in seeds]
    together.reset_rows(np.arange(4), np.stack([d[0] for d in draws]), [d[1] for d in draws])
    singles = []
    for s in seeds:
        one = core_for(sc, dt=0.05)
        reset_from_seeds(one, sc, [s])
        singles.append(one)
    u = np.sin(np.arange(4 * sc.n_agents, dtype=float)).reshape(4, -1)
    for _ in range(60):
        batch.step(u)
        together.step(u)
        for i, one in enumerate(singles):
            one.step(u[i:i + 1])
    for i, one in enumerate(singles):
        assert np.array_equal(batch.x[i], one.x[0]) and np.array_equal(batch.r[i], one.r[0])
        assert np.array_equal(together.x[i], one.x[0])
    assert len({batch.x[i].tobytes() for i in range(4)}) == 4  # seeds differ


def test_same_seed_identical_other_seed_differs() -> None:
    sc = make_scenario("time-varying", variation="smooth-random")
    runs = []
    for seed in (5, 5, 6):
        core = core_for(sc, dt=0.05)
        reset_from_seeds(core, sc, [seed])
        run(core, 40)
        runs.append(core.x[0].copy())
    assert np.array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


# ----------------------------------------------------------------------------- divergence guard
@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_divergence_guard_flags_freezes_and_others_advance(method: str) -> None:
    stable, unstable = constant_sample(*PAPER["a"]), constant_sample((-30.0, -30.0, -30.0), PAPER["a"][1])
    core = ConsensusCore(LINE3, batch_size=2, dt=0.01, method=method, divergence_bound=1e6)
    core.reset_rows(np.arange(2), np.tile(PAPER_X0, (2, 1)), [stable, unstable])
    newly_seen = np.zeros(2, dtype=bool)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in range(1000):
            newly = core.step(np.zeros((2, 3)))
            assert not (newly & newly_seen).any()  # reported once
            if newly[1]:
                flagged_at, x_at = k + 1, core.x[1].copy()
                assert np.max(np.abs(core.x[1])) > 1e6  # the step that crossed the bound is stored
            newly_seen |= newly
            assert np.all(np.isfinite(core.x)) and np.all(np.isfinite(core.r))
    assert core.diverged.tolist() == [False, True]
    # crossing time: the fastest mode grows like e^{(30 + sqrt 2) t} from |x| ~ 1
    assert 0.3 < flagged_at * 0.01 < 0.6
    np.testing.assert_array_equal(core.x[1], x_at)  # frozen
    assert core.t[1] == pytest.approx(flagged_at * 0.01)
    assert core.t[0] == pytest.approx(10.0)  # the stable row kept advancing, and correctly
    truth = scipy.linalg.expm(paper_matrix("a") * 10.0) @ PAPER_X0
    np.testing.assert_allclose(core.x[0], truth, rtol=1e-9 if method == "exact" else 1e-7)
    # a reset clears the flag
    core.reset_rows(np.array([1]), PAPER_X0[None], [stable])
    assert not core.diverged[1] and core.t[1] == 0.0
    run(core, 100)  # resetting row 1 leaves row 0's cached discretisation alone
    tol = 1e-9 if method == "exact" else 1e-7
    np.testing.assert_allclose(core.x[0], scipy.linalg.expm(paper_matrix("a") * 11.0) @ PAPER_X0, rtol=tol)
    np.testing.assert_allclose(core.x[1], scipy.linalg.expm(paper_matrix("a") * 1.0) @ PAPER_X0, rtol=tol)


@pytest.mark.parametrize("method", ["exact", "rk4"])
def test_divergence_guard_overflow_in_one_step(method: str) -> None:
    """alpha = -1e5: expm(A dt) itself overflows; the state stays the last finite one, no warning."""
    huge = constant_sample((-1e5, -1e5, -1e5), PAPER["a"][1])
    core = ConsensusCore(LINE3, batch_size=2, dt=0.5, method=method)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        core.reset_rows(np.arange(2), np.tile(PAPER_X0, (2, 1)), [huge, constant_sample(*PAPER["a"])])
        newly = core.step(np.zeros((2, 3)))
        assert newly.tolist() == [True, False]
        for _ in range(3):
            assert not core.step(np.zeros((2, 3))).any()
    assert np.all(np.isfinite(core.x)) and core.diverged.tolist() == [True, False]
    assert np.max(np.abs(core.x[0])) <= 2e6  # clipped to 2 * divergence_bound (or the last state)
    assert core.t.tolist() == pytest.approx([0.5, 2.0])


def test_divergence_guard_clips_an_overflowing_step() -> None:
    """A finite but huge step result (e^{200}) is stored clipped to +-2 bound, sign kept."""
    core = ConsensusCore(LINE3, batch_size=1, dt=0.01, method="exact", divergence_bound=1e3)
    core.reset_rows(np.array([0]), np.array([[1.0, 1.0, -1.0]]), [constant_sample((-2e4, -1.0, -1.0),
                                                                                 (0.0, 0.0, 0.0, 0.0))])
    assert core.step(np.zeros((1, 3))).tolist() == [True]
    np.testing.assert_allclose(core.x[0], [2e3, np.exp(0.01), -np.exp(0.01)], rtol=1e-12)


def test_step_and_reset_return_snapshots() -> None:
    core = ConsensusCore(LINE3, batch_size=2, dt=0.1)
    core.reset_rows(np.arange(2), np.tile(PAPER_X0, (2, 1)), [constant_sample(*PAPER["a"])] * 2)
    x_before, t_before = core.x, core.t
    saved = x_before.copy()
    core.step(np.ones((2, 3)))
    np.testing.assert_array_equal(x_before, saved)
    assert t_before.tolist() == [0.0, 0.0]
    a, _ = core.coefficients()
    a[:] = 99.0
    assert np.all(core.coefficients()[0] != 99.0)


def test_coefficients_are_the_true_ones_at_the_current_time() -> None:
    sc, x0, c = tv_case("sinusoidal")
    core = core_for(sc, dt=0.1)
    core.reset_rows(np.array([0]), x0[None], [c])
    run(core, 7)
    t = core.t[0]
    a, b = core.coefficients()
    amp, w = sc.amplitude, c.omega[0]
    np.testing.assert_allclose(a[0], c.alpha_bar * (1 + amp * np.sin(w * t + c.phase_alpha[:, 0])))
    np.testing.assert_allclose(b[0], c.beta_bar * (1 + amp * np.sin(w * t + c.phase_beta[:, 0])))


# ----------------------------------------------------------------------------- validation
def test_constructor_validation() -> None:
    bad: list[tuple[dict[str, Any], str]] = [
           ({"batch_size": 0}, "batch_size"), ({"batch_size": 1.5}, "batch_size"), ({"dt": 0.0}, "dt"),
           ({"dt": -0.1}, "dt"), ({"dt": float("nan")}, "dt"), ({"method": "euler"}, "method.*rk4"),
           ({"kernel": "gpu"}, "kernel.*sparse"), ({"substeps": 0}, "substeps"),
           ({"divergence_bound": 0.0}, "divergence_bound"), ({"dtype": np.int32}, "dtype"),
           ({"dtype": "nonsense"}, "dtype"), ({"xi": np.ones(3)}, "xi"),
           ({"xi": np.array([1.0, -1.0])}, "xi"), ({"variation": "square"}, "variation"),
           ({"variation": "sinusoidal", "amplitude": -1.0}, "amplitude"),
           ({"method": "exact", "variation": "sinusoidal", "amplitude": 0.2}, "exact.*constant")]
    for kw, match in bad:
        args = {"batch_size": 1, "dt": 0.1, **kw}
        with pytest.raises(InvalidParameterError, match=match):
            ConsensusCore(LINE3, **args)
    with pytest.raises(InvalidParameterError, match="graph"):
        ConsensusCore("line", batch_size=1, dt=0.1)  # type: ignore[arg-type]


def test_auto_method_and_kernel() -> None:
    assert ConsensusCore(LINE3, batch_size=1, dt=0.1).method == "exact"
    assert ConsensusCore(LINE3, batch_size=1, dt=0.1, variation="sinusoidal", amplitude=0.1).method == "rk4"
    assert ConsensusCore(LINE3, batch_size=1, dt=0.1, variation="sinusoidal", amplitude=0.0).method == "exact"
    big = make_graph("ring", 100)
    assert ConsensusCore(big, batch_size=1, dt=0.1).method == "rk4"
    assert ConsensusCore(big, batch_size=1, dt=0.1).kernel == "sparse"


def test_step_and_reset_validation() -> None:
    core = ConsensusCore(LINE3, batch_size=2, dt=0.1)
    good = [constant_sample(*PAPER["a"])] * 2
    with pytest.raises(InvalidParameterError, match="x0"):
        core.reset_rows(np.arange(2), np.zeros((2, 4)), good)
    with pytest.raises(InvalidParameterError, match=r"x0.*finite"):
        core.reset_rows(np.arange(2), np.full((2, 3), np.nan), good)
    with pytest.raises(InvalidParameterError, match="rows"):
        core.reset_rows(np.array([2]), np.zeros((1, 3)), good[:1])
    with pytest.raises(InvalidParameterError, match="samples"):
        core.reset_rows(np.arange(2), np.zeros((2, 3)), good[:1])
    with pytest.raises(InvalidParameterError, match="beta_bar"):
        core.reset_rows(np.array([0]), np.zeros((1, 3)), [constant_sample((1, 1, 1), (1, 1))])
    core.reset_rows(np.arange(2), np.zeros((2, 3)), good)
    with pytest.raises(InvalidActionError, match="shape"):
        core.step(np.zeros(3))
    with pytest.raises(InvalidActionError, match="finite"):
        core.step(np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]))
    assert core.t.tolist() == [0.0, 0.0]  # nothing advanced


# ----------------------------------------------------------------------------- properties
@st.composite
def small_problems(draw: st.DrawFn) -> tuple[Scenario, int, float]:
    family = draw(st.sampled_from(["line", "ring", "star", "complete", "erdos-renyi", "small-world",
                                   "scale-free", "grid"]))
    n = draw(st.integers(3, 9))
    sc = make_scenario(draw(st.sampled_from(["constant", "antagonistic"])), graph=family, n_agents=n,
                       graph_seed=draw(st.integers(0, 50)),
                       alpha_range=(draw(st.floats(-0.5, 1.0)), 1.5))
    return sc, draw(st.integers(0, 2**16)), draw(st.floats(0.001, 0.1))


@given(small_problems(), st.sampled_from(["dense", "sparse"]))
def test_property_exact_vs_rk4_close_and_finite(problem: tuple[Scenario, int, float], kernel: str) -> None:
    sc, seed, dt_scale = problem
    x0, c = sc.sample(np.random.default_rng(seed))
    a = dense_plant(sc.graph.to_networkx(), c.alpha_bar, c.beta_bar)
    dt = dt_scale / max(1.0, float(np.linalg.norm(a, 2)))  # ||A|| dt <= 0.1
    u = np.random.default_rng(seed + 1).uniform(-1, 1, (1, sc.n_agents))
    cores = [core_for(sc, dt=dt, method="exact"), core_for(sc, dt=dt, method="rk4", kernel=kernel)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for core in cores:
            core.reset_rows(np.array([0]), x0[None], [c])
            run(core, 20, u)
            assert np.all(np.isfinite(core.x)) and np.all(np.isfinite(core.r))
    # independent truth for the held input
    aug = np.zeros((sc.n_agents + 1,) * 2)
    aug[:-1, :-1], aug[:-1, -1] = a, u[0]
    truth = (scipy.linalg.expm(aug * 20 * dt) @ np.append(x0, 1.0))[:-1]
    scale = max(1.0, np.max(np.abs(truth)))
    assert np.max(np.abs(cores[0].x[0] - truth)) <= 1e-10 * scale
    # RK4 under a held input is RK4 on z' = M z, z = (x, 1), M = aug: each step multiplies z by
    # the degree-4 Taylor polynomial T(hM) instead of exp(hM), and with theta = ||hM||_2
    # ||T^N - exp(NhM)|| <= N ||T - exp(hM)|| e^((N-1) theta) <= N theta^5 / 5! e^(N theta)
    steps = 20 * cores[1].substeps
    theta = float(np.linalg.norm(aug, 2)) * dt / cores[1].substeps
    bound = steps * theta**5 / 120 * np.exp(steps * theta) * float(np.linalg.norm(np.append(x0, 1.0)))
    assert np.linalg.norm(cores[1].x[0] - truth) <= bound + 1e-12 * scale


@given(st.sampled_from(["line", "ring", "star", "complete", "grid", "scale-free"]), st.integers(3, 40),
       st.booleans(), st.booleans())
def test_property_observation_size_depends_on_degree_not_n(family: str, n: int, prev: bool, tf: bool) -> None:
    graph = make_graph(family, n, seed=0)
    obs = LocalObservation(graph, prev_action=prev, time_feature=tf)
    assert obs.size == 3 + 3 * graph.max_degree + int(prev) + int(tf)
    x = np.zeros((2, n))
    assert obs.build(x, x, t=np.zeros(2), horizon=1.0).shape == (2, n, obs.size)
    if family in ("line", "ring", "grid"):
        expected_d = {"line": 2, "ring": 2, "grid": graph.max_degree}[family]
        assert obs.size == 3 + 3 * expected_d + int(prev) + int(tf)


# ----------------------------------------------------------------------------- no NaN or inf escapes
@pytest.mark.parametrize(("kw", "method"), [
    ({"xi": (1e41, 1e41)}, "exact"), ({"dt": 1e39}, "exact"), ({"xi": (1e41, 1e41)}, "rk4"),
    ({"xi": (1e300, 1e300), "dt": 1e10}, "exact"),
])
def test_reference_steps_that_cannot_be_accurate_are_refused(kw: dict[str, Any], method: str) -> None:
    """A reference step ``dt lambda_max(L_xi)`` beyond MAX_REFERENCE_RATE (here up to overflow) is
    refused at construction, naming xi, dt and the bound: expm(-L_xi dt) there is inaccurate (tens
    of percent at 1e15, an exact zero or NaN beyond), which no guard of the plant would see."""
    import consensus_env as ce
    from consensus_env.core import MAX_REFERENCE_RATE

    with pytest.raises(InvalidParameterError, match=r"xi, dt: dt \* lambda_max\(L_xi\) = .* exceeds 1e\+06"):
        ce.parallel_env("paper-a", method=method, **kw)
    assert MAX_REFERENCE_RATE == 1e6
    # just inside the bound the exact reference step is still the consensus projection's limit
    lam = 3.0  # lambda_max of the unit-weight path on 3 agents
    core = make_core(make_scenario("paper-a"), 1, 0.9 * MAX_REFERENCE_RATE / lam, "exact")
    core.reset_rows(np.array([0]), PAPER_X0[None], [constant_sample(*PAPER["a"])])
    np.testing.assert_allclose(core.reference_transition, np.full((3, 3), 1 / 3), rtol=0, atol=1e-10)


def test_guard_clips_to_a_finite_cap_even_for_huge_bounds() -> None:
    """paper-d with dt = 10, u_max = 1e308, divergence_bound = 1e308: an env refuses the bound (its
    scenario's magnitude limits); a core built with it directly trips its guard on the overflowing
    step and stores the largest finite float (2 * 1e308 is inf), never inf."""
    import consensus_env as ce

    with pytest.raises(InvalidParameterError, match="divergence_bound"):
        ce.parallel_env("paper-d", dt=10.0, u_max=1e308, divergence_bound=1e308)
    for backend in ("numpy", "auto"):
        core = ConsensusCore(LINE3, batch_size=2, dt=10.0, method="exact", divergence_bound=1e308,
                             backend=backend)
        core.reset_rows(np.arange(2), np.tile(PAPER_X0, (2, 1)), [constant_sample(*PAPER["d"])] * 2)
        u = np.zeros((2, 3))
        u[0] = 1e308
        assert core.step(u).tolist() == [True, False]
        assert np.all(np.isfinite(core.x)) and np.abs(core.x[0]).max() == np.finfo(np.float64).max
    with pytest.raises(InvalidParameterError, match="divergence_bound: must be a finite number"):
        ConsensusCore(LINE3, batch_size=1, dt=0.1, divergence_bound=float("inf"))


# ----------------------------------------------------------------------------- substeps="auto"
def test_auto_step_rate_is_the_root_of_the_local_error_bound() -> None:
    from consensus_env.core import AUTO_LOCAL_ERROR, AUTO_STEP_RATE

    def bound(z: float) -> float:
        return z**5 / 120 * np.exp(z)

    assert bound(AUTO_STEP_RATE) <= AUTO_LOCAL_ERROR < bound(AUTO_STEP_RATE + 1e-4)


@pytest.mark.parametrize(("graph", "dt"), [("scale-free", 0.2), ("complete", 0.2), ("ring", 0.2),
                                           ("star", 0.05)])
def test_auto_substeps_integrate_any_step_accurately(graph: str, dt: float) -> None:
    """dt = 0.2 with time-varying coefficients on graphs whose reference model one RK4 step
    cannot integrate: "auto" picks substeps that meet the stated local error bound (1e-6 of the
    state's scale per substep), checked against solve_ivp (DOP853 at 1e-12) over 10 steps of a
    held input, for the plant and the reference model; the fewest such substeps (one fewer
    violates the rate bound h Lambda <= AUTO_STEP_RATE)."""
    from consensus_env.core import AUTO_STEP_RATE, auto_substeps, plant_rate_bound, reference_lambda_max

    sc = make_scenario("time-varying", graph=graph, n_agents=12, graph_seed=1, amplitude=0.5, frequency=3.0)
    s = auto_substeps(sc, dt)
    rate = max(plant_rate_bound(sc), reference_lambda_max(sc.graph, sc.xi_array(), upper_bound=0.0))
    assert dt / s * rate <= AUTO_STEP_RATE < dt / max(s - 1, 1e-9) * rate
    core = make_core(sc, 1, dt, "auto", substeps="auto", backend="numpy")
    assert core.method == "rk4" and core.substeps == s > 1
    x0, c = sc.sample(np.random.default_rng(5))
    core.reset_rows(np.array([0]), x0[None], [c])
    u = np.linspace(-1.0, 1.0, sc.n_agents)
    lap = sc.graph.laplacian(sc.xi_array())
    x, r = x0.copy(), x0.copy()
    for k in range(10):
        core.step(u[None])
        x = solve_ivp(independent_rhs(sc.graph, c, sc.amplitude, u), (k * dt, (k + 1) * dt), x,
                      method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        r = scipy.linalg.expm(-lap * dt) @ r
        scale = max(1.0, float(np.max(np.abs(x))))
        # s substeps per step, each within 1e-6 of the scale (a stable plant does not amplify them much)
        np.testing.assert_allclose(core.x[0], x, rtol=0, atol=(k + 1) * s * 1e-6 * scale)
        np.testing.assert_allclose(core.r[0], r, rtol=0, atol=(k + 1) * s * 1e-6)
    assert make_core(sc, 1, dt, "auto", substeps=3, backend="numpy").substeps == 3  # explicit ints stay
    constant = make_core(make_scenario("constant", graph=graph, n_agents=12), 1, dt, substeps="auto")
    assert constant.method == "exact" and constant.substeps == 1  # the exact step needs no substeps


def test_auto_substeps_refuse_what_no_sane_count_integrates() -> None:
    from consensus_env.core import MAX_AUTO_SUBSTEPS, auto_substeps

    sc = make_scenario("time-varying")
    assert auto_substeps(sc, 0.01) == 1  # the default scenario at the default step: one substep
    msg = rf"substeps: 'auto' would need .* at most {MAX_AUTO_SUBSTEPS}"
    with pytest.raises(InvalidParameterError, match=msg):
        auto_substeps(sc, 1e3)
