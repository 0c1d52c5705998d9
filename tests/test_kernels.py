"""The compiled backend (numba) against the numpy reference backend, and the fallback.

The numpy path is itself checked against expm / solve_ivp in test_core.py; here every compiled
path (exact, RK4 sparse with constant and time-varying coefficients, float32, substeps, the
divergence guard, serial and parallel, the observation builder) must agree with it to round-off
on random scenarios. numba is optional: the comparisons skip without it, the fallback tests run
either way.
"""

from __future__ import annotations

import os
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from consensus_env import backends
from consensus_env.backends import numba as kernels
from consensus_env.backends import numpy as reference
from consensus_env.core import ConsensusCore
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario, make_scenario

needs_numba = pytest.mark.skipif(not kernels.AVAILABLE, reason="numba not installed (or disabled)")

FAMILIES = ["line", "ring", "star", "complete", "erdos-renyi", "small-world", "scale-free", "grid"]


def core_pair(sc: Scenario, batch: int, **kw: Any) -> tuple[ConsensusCore, ConsensusCore]:
    """The same core twice: numpy reference path and compiled path."""
    args: dict[str, Any] = {"batch_size": batch, "dt": kw.pop("dt", 0.05), "xi": sc.xi_array(),
                            "variation": sc.variation,
                            "amplitude": sc.amplitude if sc.time_varying else 0.0,
                            "divergence_bound": sc.divergence_bound, **kw}
    ref = ConsensusCore(sc.graph, backend="numpy", **{**args, "kernel": "sparse"})
    fast = ConsensusCore(sc.graph, backend="numba", **args)
    assert ref.backend == "numpy" and fast.backend == "numba"
    return ref, fast


def reset_both(cores: tuple[ConsensusCore, ...], sc: Scenario, seed: int) -> None:
    rng = np.random.default_rng(seed)
    b = cores[0].batch_size
    draws = [sc.sample(rng) for _ in range(b)]
    x0 = np.stack([d[0] for d in draws])
    for core in cores:
        core.reset_rows(np.arange(b), x0, [d[1] for d in draws])


def step_both(ref: ConsensusCore, fast: ConsensusCore, seed: int, steps: int = 40) -> None:
    """The same random inputs ``u`` in ``[-2, 2]`` for ``steps`` steps of both cores."""
    u = np.random.default_rng(seed).uniform(-2, 2, (steps, *ref.x.shape))
    for k in range(steps):
        ref.step(u[k])
        fast.step(u[k])


def assert_same_state(ref: ConsensusCore, fast: ConsensusCore, rtol: float) -> None:
    scale = max(1.0, float(np.max(np.abs(ref.x))), float(np.max(np.abs(ref.r))))
    np.testing.assert_array_equal(fast.diverged, ref.diverged)
    np.testing.assert_array_equal(fast.t, ref.t)
    np.testing.assert_allclose(fast.x, ref.x, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(fast.r, ref.r, rtol=rtol, atol=rtol * scale)
    assert fast.x.dtype == ref.x.dtype and fast.r.dtype == ref.r.dtype


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    family = draw(st.sampled_from(FAMILIES))
    n = draw(st.integers(3, 12))
    variation = draw(st.sampled_from(["constant", "sinusoidal", "smooth-random"]))
    name = "constant" if variation == "constant" else "time-varying"
    sc = make_scenario(name, graph=family, n_agents=n, graph_seed=draw(st.integers(0, 20)),
                       variation=variation, amplitude=draw(st.floats(0.05, 0.8)),
                       frequency=draw(st.floats(0.5, 5.0)),
                       antagonistic_fraction=draw(st.sampled_from([0.0, 0.5])),
                       xi=None)
    if draw(st.booleans()):  # non-uniform reference weights: the kernels' other branch
        sc = sc.replace(xi=tuple(draw(st.lists(st.floats(0.2, 3.0), min_size=sc.graph.m,
                                               max_size=sc.graph.m))))
    return sc


# ----------------------------------------------------------------------------- compiled vs numpy
@needs_numba
@given(scenarios(), st.integers(1, 5), st.integers(1, 3), st.sampled_from(["float64", "float32"]),
       st.integers(0, 2**16))
def test_property_rk4_kernel_matches_numpy(sc: Scenario, batch: int, substeps: int, dtype: str,
                                          seed: int) -> None:
    ref, fast = core_pair(sc, batch, method="rk4", substeps=substeps, dtype=np.dtype(dtype))
    assert fast.kernel == "sparse"
    reset_both((ref, fast), sc, seed)
    step_both(ref, fast, seed)
    assert_same_state(ref, fast, 1e-11 if dtype == "float64" else 2e-5)
    a_ref, b_ref = ref.coefficients()
    a_fast, b_fast = fast.coefficients()
    np.testing.assert_array_equal(a_fast, a_ref)
    np.testing.assert_array_equal(b_fast, b_ref)


def resolved(col_ext: np.ndarray, n: int, ne: int) -> np.ndarray:
    """The neighbour each edge of a :func:`kernels.halo_columns` array reads."""
    c = col_ext[:ne].astype(np.int64)
    halo = c >= n
    c[halo] = col_ext[ne + c[halo] - n]
    return c


@pytest.mark.parametrize(("family", "n"), [pytest.param("small-world", 40_000, marks=pytest.mark.slow),
                                           pytest.param("ring", 40_000, marks=pytest.mark.slow),
                                           pytest.param("random", 40_000, marks=pytest.mark.slow),
                                           ("small-world", 2_000)])
def test_halo_columns_read_the_same_neighbours(family: str, n: int) -> None:
    """Every edge of the RK4 kernel's column array reads the edge list's neighbour; the far ones
    (and only they) through the halo, in edge order; no halo for a random graph (most edges far)
    or below HALO_MIN_AGENTS agents."""
    import networkx as nx

    g = (make_graph(nx.random_regular_graph(4, n, seed=3)) if family == "random"
         else make_graph(family, n, seed=3, **({"k": 4, "p": 0.1} if family == "small-world" else {})))
    col_ext = kernels.halo_columns(n, g.row, g.col)
    ne = g.num_directed_edges
    np.testing.assert_array_equal(resolved(col_ext, n, ne), g.col)
    far = np.abs(g.col - g.row) > kernels.HALO_REACH
    nf = col_ext.shape[0] - ne
    assert col_ext.dtype == np.int32
    if family == "random" or n < kernels.HALO_MIN_AGENTS:
        assert far.mean() > kernels.HALO_MAX_SHARE or n < kernels.HALO_MIN_AGENTS
        assert nf == 0
    else:
        assert 0 < nf == far.sum()  # (the ring: its two wrap-around edges each way)
        np.testing.assert_array_equal(col_ext[:ne][far], n + np.arange(nf))
        np.testing.assert_array_equal(col_ext[:ne][~far], g.col[~far])


def halo_everywhere(mp: pytest.MonkeyPatch) -> None:
    """Every edge through the RK4 kernel's halo (reach 0), at any size and share of far edges."""
    mp.setattr(kernels, "HALO_REACH", 0)
    mp.setattr(kernels, "HALO_MAX_SHARE", 1.0)
    mp.setattr(kernels, "HALO_MIN_AGENTS", 0)


def rk4_stepper(sc: Scenario, batch: int, substeps: int, path: str) -> Any:
    """An RK4 core in the dtype ``path`` ("float64", "float32"), or for ``path = "env"`` an engine."""
    if path == "env":
        return BatchedConsensusEnv(sc, batch_size=batch, method="rk4", substeps=substeps)
    return core_pair(sc, batch, method="rk4", substeps=substeps, dtype=np.dtype(path))[1]


def assert_same_steps(first: Any, second: Any, path: str, sc: Scenario, batch: int, seed: int) -> None:
    """Two :func:`rk4_stepper` s reset alike and stepped under the same 12 random actions: ``x, r,
    t, diverged`` (and, for engines, every output of the fused step) bit for bit."""
    cores = (first.core, second.core) if path == "env" else (first, second)
    if path == "env":
        for eng in (first, second):
            eng.seed_rows(range(batch), [seed + b for b in range(batch)])
            eng.reset_rows(np.arange(batch))
    else:
        reset_both(cores, sc, seed)
    actions = np.random.default_rng(seed).uniform(-2, 2, (12, batch, sc.n_agents))
    for a in actions:
        if path == "env":
            for v1, v2 in zip(first.step_observe(a)[:5], second.step_observe(a)[:5], strict=True):
                np.testing.assert_array_equal(v1, v2)
        else:
            for core in cores:
                core.step(a)
        for name in ("x", "r", "t", "diverged"):
            np.testing.assert_array_equal(getattr(cores[0], name), getattr(cores[1], name))


@needs_numba
@given(scenarios(), st.integers(1, 4), st.integers(1, 3), st.sampled_from(["float64", "float32", "env"]),
       st.integers(0, 2**16))
def test_property_halo_step_is_the_plain_step(sc: Scenario, batch: int, substeps: int, path: str,
                                              seed: int) -> None:
    """The RK4 kernel reading every neighbour through its halo (reach 0: all edges far) against the
    plain edge list, bit for bit: the core's step (float64, float32) or the environments' fused
    step ("env")."""
    with pytest.MonkeyPatch.context() as mp:
        halo_everywhere(mp)
        halo = rk4_stepper(sc, batch, substeps, path)
    plain = rk4_stepper(sc, batch, substeps, path)
    cores = (halo.core, plain.core) if path == "env" else (halo, plain)
    assert cores[0].stepper.col.shape[0] == 2 * sc.graph.num_directed_edges  # every edge, and its halo slot
    assert cores[1].stepper.col.shape[0] == sc.graph.num_directed_edges
    assert_same_steps(halo, plain, path, sc, batch, seed)


def test_pad_width_rule() -> None:
    """One slot (the plain loop) for small or nearly regular graphs; else the fewest slots that
    leave at most PAD_MAX_OVERFLOW of the agents with more neighbours, capped at PAD_MAX_WIDTH;
    the expected widths from the degree counts, by hand."""
    assert kernels.PAD_MAX_OVERFLOW == 0.125 and kernels.PAD_MAX_WIDTH == 8  # the cases below assume them
    m = kernels.PAD_MIN_AGENTS

    def width(degrees: list[int]) -> int:
        return kernels.pad_width(np.r_[0, np.cumsum(degrees)])

    assert width([3] * (m // 2) + [4] * (m // 4) + [5] * (m // 4)) == 5  # a half not of degree 3; 1/4 above 4
    assert width([3] * (m // 2) + [4] * (m // 2 - m // 8) + [5] * (m // 8)) == 4  # 1/8 above 4: allowed
    assert width(([3] * 3 + [6]) * (m // 4) + [3] * 4) == 6  # 1/4 of degree 6: a loop of 6 slots
    assert width([3] * (m - m // 8) + [9] * (m // 8)) == 1  # 1/8 not of the commonest degree: predicted
    assert width([3] * (m // 2) + [4] * (m // 2 - 1)) == 1  # the same mix, too few agents: learned
    assert width([3] * (m // 2) + [12] * m) == 8  # capped
    assert width([4] * 2 * m) == 1  # regular: predicted
    g = make_graph("small-world", 10_000, seed=0, k=4, p=0.1)  # the benchmark's graph
    deg = np.diff(g.indptr)
    assert np.mean(deg != 4) > 0.125 and np.mean(deg > 4) > 0.125 >= np.mean(deg > 5)  # so 5
    assert kernels.pad_width(g.indptr) == 5
    assert kernels.pad_width(make_graph("small-world", 1000, seed=0, k=4, p=0.1).indptr) == 1


@needs_numba
@given(scenarios(), st.integers(1, 4), st.integers(1, 3), st.sampled_from(["float64", "float32", "env"]),
       st.integers(1, 9), st.booleans(), st.integers(0, 2**16))
def test_property_padded_slots_are_the_plain_sums(sc: Scenario, batch: int, substeps: int, path: str,
                                                  width: int, halo: bool, seed: int) -> None:
    """The RK4 kernel with ``width`` edge slots per agent (the literal widths 4, 5 and the loop;
    slots past an agent's degree read the zero after the halo) against one slot (the plain
    loop over the edge list), bit for bit: the core's step (float64, float32) or the environments'
    fused step ("env"); with every edge through the halo or none."""
    def build(w: int) -> Any:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(kernels, "pad_width", lambda indptr: w)  # the core asks for it once, when built
            if halo:
                halo_everywhere(mp)
            return rk4_stepper(sc, batch, substeps, path)

    padded, plain = build(width), build(1)
    cores = (padded.core, plain.core) if path == "env" else (padded, plain)
    assert [int(c.stepper.compiled.args[1][7]) for c in cores] == [width, 1]  # consts[7]: the width in use
    assert_same_steps(padded, plain, path, sc, batch, seed)


@needs_numba
@given(scenarios().filter(lambda s: not s.time_varying), st.integers(1, 5),
       st.sampled_from(["float64", "float32"]), st.integers(0, 2**16))
def test_property_exact_kernel_matches_numpy(sc: Scenario, batch: int, dtype: str, seed: int) -> None:
    ref, fast = core_pair(sc, batch, method="exact", dtype=np.dtype(dtype))
    reset_both((ref, fast), sc, seed)
    step_both(ref, fast, seed)
    assert_same_state(ref, fast, 1e-11 if dtype == "float64" else 2e-5)


@needs_numba
def test_stage_times_with_large_steps_and_substeps() -> None:
    """Coefficients varying fast within a step: a stage time off by any fraction of h would show
    far above round-off (the reference path's stage times are checked in test_core)."""
    sc = make_scenario("time-varying", graph="ring", n_agents=7, variation="smooth-random",
                       amplitude=0.9, frequency=20.0)
    for substeps in (1, 2, 3):
        ref, fast = core_pair(sc, 3, method="rk4", substeps=substeps, dt=0.1)
        reset_both((ref, fast), sc, 11)
        u = np.full((3, 7), 0.3)
        for _ in range(30):
            ref.step(u)
            fast.step(u)
        assert_same_state(ref, fast, 1e-12)
        # and a control: the same core stepped at half the step differs by far more than that
        half, _ = core_pair(sc, 3, method="rk4", substeps=substeps, dt=0.05)
        reset_both((half,), sc, 11)
        for _ in range(60):
            half.step(u)
        assert np.max(np.abs(half.x - ref.x)) > 1e-9


@needs_numba
def test_divergence_guard_matches_numpy() -> None:
    """Unstable rows diverge on the same step in both paths, freeze at the same values, and the
    stable rows keep agreeing; no NaN or inf is stored."""
    sc = make_scenario("constant", graph="ring", n_agents=6, alpha_range=(-3.0, -2.0),
                       divergence_bound=50.0)
    for method in ("exact", "rk4"):
        ref, fast = core_pair(sc, 4, method=method, dt=0.05)
        reset_both((ref, fast), sc, 3)
        u = np.zeros((4, 6))
        u[0] = -50.0  # row 0 pushed harder
        seen_ref, seen_fast = np.zeros(4, bool), np.zeros(4, bool)
        for _ in range(200):
            seen_ref |= ref.step(u)
            seen_fast |= fast.step(u)
            np.testing.assert_array_equal(fast.diverged, ref.diverged)
        assert seen_ref.all() and np.array_equal(seen_ref, seen_fast)
        assert np.all(np.isfinite(fast.x)) and np.all(np.abs(fast.x) <= 2 * 50.0)
        assert_same_state(ref, fast, 1e-11)


@needs_numba
def test_overflow_to_inf_in_one_step_is_guarded() -> None:
    sc = make_scenario("paper-a")
    ref, fast = core_pair(sc, 2, method="rk4", dt=0.5)
    reset_both((ref, fast), sc, 0)
    u = np.array([[1e300, 0.0, 0.0], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(fast.step(u), ref.step(u))
    assert fast.diverged.tolist() == [True, False]
    assert np.all(np.isfinite(fast.x))
    assert_same_state(ref, fast, 1e-12)


@needs_numba
def test_non_finite_input_raises_and_changes_nothing() -> None:
    sc = make_scenario("time-varying", n_agents=5)
    for method in ("exact", "rk4"):
        s = sc if method == "rk4" else make_scenario("constant", n_agents=5)
        _, fast = core_pair(s, 2, method=method)
        reset_both((fast,), s, 0)
        x, t = fast.x, fast.t.copy()
        u = np.zeros((2, 5))
        u[1, 3] = np.nan
        with pytest.raises(InvalidActionError, match="finite"):
            fast.step(u)
        assert fast.x is x and np.array_equal(fast.t, t)
        with pytest.raises(InvalidActionError, match="shape"):
            fast.step(np.zeros((3, 5)))


@needs_numba
def test_rows_do_not_depend_on_batch_and_parallel_equals_serial(monkeypatch: pytest.MonkeyPatch) -> None:
    sc = make_scenario("time-varying", graph="small-world", n_agents=40, variation="smooth-random")
    rng = np.random.default_rng(5)
    draws = [sc.sample(rng) for _ in range(8)]
    x0 = np.stack([d[0] for d in draws])
    u = rng.uniform(-1, 1, (10, 8, 40))
    results = {}
    for threshold in (0, 10**12):  # always parallel / never parallel
        monkeypatch.setattr(kernels, "PARALLEL_MIN_WORK", threshold)
        core = ConsensusCore(sc.graph, batch_size=8, dt=0.02, variation=sc.variation,
                             amplitude=sc.amplitude, backend="numba")
        core.reset_rows(np.arange(8), x0, [d[1] for d in draws])
        for k in range(10):
            core.step(u[k])
        results[threshold] = core.x.copy()
    np.testing.assert_array_equal(results[0], results[10**12])
    single = ConsensusCore(sc.graph, batch_size=1, dt=0.02, variation=sc.variation, amplitude=sc.amplitude,
                           backend="numba")
    single.reset_rows(np.array([5]) - 5, x0[5:6], [draws[5][1]])
    for k in range(10):
        single.step(u[k, 5:6])
    np.testing.assert_array_equal(single.x[0], results[0][5])


@needs_numba
@given(st.sampled_from(FAMILIES), st.integers(3, 15), st.booleans(), st.booleans(), st.integers(1, 4),
       st.sampled_from(["float32", "float64"]))
def test_property_observation_kernel_matches_numpy(family: str, n: int, prev: bool, tf: bool, batch: int,
                                                   dtype: str) -> None:
    graph = make_graph(family, n, seed=1)
    ob = LocalObservation(graph, prev_action=prev, time_feature=tf, dtype=np.dtype(dtype))
    rng = np.random.default_rng(n)
    x, r = rng.normal(size=(batch, n)), rng.normal(size=(batch, n))
    kwargs: dict[str, Any] = {"t": rng.uniform(0, 5, batch), "horizon": 5.0,
                              "prev_action": rng.uniform(-1, 1, (batch, n))}
    fast = kernels.observe(ob, x, r, kwargs["t"], kwargs["horizon"], kwargs["prev_action"])
    plain = ob.build(x, r, **kwargs)
    assert fast.dtype == plain.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(fast, plain)


# ----------------------------------------------------------------------------- the fallback
def test_fallback_path_without_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the kernels unavailable: auto resolves to numpy, numba is refused by name, the core and
    the observation builder run their numpy paths and still give correct values."""
    monkeypatch.setattr(kernels, "AVAILABLE", False)
    assert backends.resolve_backend("auto") == "numpy" and backends.get_backend() is reference
    with pytest.raises(InvalidParameterError, match="backend"):
        backends.resolve_backend("numba")
    with pytest.raises(InvalidParameterError, match="backend"):
        backends.resolve_backend("cuda")
    graph = make_graph("line", 3)
    core = ConsensusCore(graph, batch_size=1, dt=0.1, variation="sinusoidal", amplitude=0.2)
    assert core.backend == "numpy"
    ob = LocalObservation(graph, prev_action=True)
    x = np.array([[1.0, 2.0, 3.0]])
    obs = ob.build(x, x * 0.5, prev_action=np.array([[0.1, 0.2, 0.3]]))
    # agent 1 (middle of the line): x, r, e, nbr x (0, 2), nbr r, mask, prev
    np.testing.assert_allclose(obs[0, 1], [2.0, 1.0, 1.0, 1.0, 3.0, 0.5, 1.5, 1.0, 1.0, 0.2], rtol=1e-7)
    np.testing.assert_allclose(obs[0, 0], [1.0, 0.5, 0.5, 2.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.1], rtol=1e-7)


def test_env_variable_disables_numba_in_a_fresh_interpreter() -> None:
    code = ("from consensus_env.backends import numba_available; "
            "from consensus_env.core import ConsensusCore; "
            "from consensus_env.graphs import make_graph; "
            "c = ConsensusCore(make_graph('ring', 5), batch_size=1, dt=0.1); "
            "print(numba_available(), c.backend)")
    env = {**os.environ, "CONSENSUS_ENV_NUMBA": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "numpy"]


def test_backend_validation_and_auto_choice() -> None:
    graph = make_graph("ring", 10)
    with pytest.raises(InvalidParameterError, match="backend"):
        ConsensusCore(graph, batch_size=1, dt=0.1, backend="gpu")
    core = ConsensusCore(graph, batch_size=1, dt=0.1, method="rk4", kernel="dense")
    assert core.backend == "numpy"  # the dense kernel is numpy's batched matmul
    auto = ConsensusCore(graph, batch_size=1, dt=0.1, method="rk4")
    assert auto.backend == ("numba" if kernels.AVAILABLE else "numpy")
    assert auto.kernel == ("sparse" if kernels.AVAILABLE else "dense")


@needs_numba
@given(st.integers(1, 6), st.integers(2, 30), st.sampled_from(["float64", "float32"]), st.booleans(),
       st.integers(0, 2**16))
def test_property_post_step_matches_the_reference(batch: int, n: int, dtype: str, local: bool,
                                                  seed: int) -> None:
    """The compiled post-step pass (clip, local reward, metrics: what the environments compute after
    every step) against the reference backend's (numpy.clip, the reward formula of
    consensus_env.rewards, consensus_env.metrics): the clip and the reward bit for bit, the metrics
    to round-off (numpy sums pairwise, the kernel in agent order)."""
    from consensus_env import metrics

    rng = np.random.default_rng(seed)
    x = (rng.normal(size=(batch, n)) * 10.0 ** rng.integers(0, 8)).astype(dtype)
    r = rng.normal(size=(batch, n)).astype(dtype)
    a = rng.uniform(-1, 1, (batch, n))
    x0m = rng.normal(size=(batch, 1))
    got = kernels.post_step(x, r, a, x0m, 1e3, 0.01, local)
    want = reference.post_step(x, r, a, x0m, 1e3, 0.01, local)
    np.testing.assert_array_equal(got.xc, np.clip(x, -1e3, 1e3))
    np.testing.assert_array_equal(got.rc, np.clip(r, -1e3, 1e3))
    np.testing.assert_array_equal(got.xc, want.xc)
    np.testing.assert_array_equal(got.rc, want.rc)
    assert got.xc.dtype == x.dtype
    if local:
        assert got.rewards is not None and want.rewards is not None
        np.testing.assert_array_equal(got.rewards, want.rewards)
        e = got.xc.astype(np.float64) - got.rc
        np.testing.assert_allclose(got.rewards, -(e * e) - 0.01 * a * a, rtol=1e-15)
    else:
        assert got.rewards is None and want.rewards is None
    for g, w in zip(got.metrics, want.metrics, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-300)
    for b in range(batch):  # and consensus_env.metrics row by row (float64 of the clipped state)
        xb = got.xc[b].astype(np.float64)
        m = got.metrics
        assert m.disagreement[b] == pytest.approx(float(metrics.disagreement(xb)), rel=1e-12, abs=1e-12)
        trk = float(np.linalg.norm(xb - got.rc[b]))
        assert m.tracking_error[b] == pytest.approx(trk, rel=1e-12, abs=1e-12)
        assert got.metrics.final_error[b] == pytest.approx(float(np.max(np.abs(xb - x0m[b, 0]))), rel=1e-15)


@needs_numba
def test_lost_links_match_numpy() -> None:
    """``set_link_state`` (links down: beta = 0) through the compiled step, constant and time-varying."""
    for name in ("constant", "time-varying"):
        sc = make_scenario(name, graph="ring", n_agents=8)
        ref, fast = core_pair(sc, 3, method="rk4")
        reset_both((ref, fast), sc, 4)
        up = (np.random.default_rng(1).random((3, sc.graph.num_directed_edges)) < 0.7).astype(float)
        u = np.full((3, 8), 0.2)
        for k in range(30):
            if k == 10:
                ref.set_link_state(up)
                fast.set_link_state(up)
            if k == 20:
                ref.set_link_state(None)
                fast.set_link_state(None)
            ref.step(u)
            fast.step(u)
        assert_same_state(ref, fast, 1e-12)


@given(st.integers(1, 16), st.floats(1e-4, 30.0), st.integers(0, 2**16))
def test_property_expm_small_matches_scipy(size: int, scale: float, seed: int) -> None:
    """The products-only expm the exact method uses at reset (no LAPACK threads) against
    scipy.linalg.expm; each matrix's result does not depend on the others in the batch."""
    import scipy.linalg

    from consensus_env.dynamics import expm_small

    m = np.random.default_rng(seed).normal(size=(3, size, size)) * scale / np.sqrt(size)
    got = expm_small(m)
    ref = scipy.linalg.expm(m)
    tol = 1e-13 if scale <= 1.0 else 1e-11  # squaring amplifies round-off with the norm, in both
    np.testing.assert_allclose(got, ref, rtol=0, atol=tol * np.abs(ref).max())
    np.testing.assert_array_equal(got[1], expm_small(m[1:2])[0])


def test_expm_small_degree_per_matrix() -> None:
    """Matrices of very different norms in one batch (each its own Taylor degree and scaling):
    each result equals the matrix's own, alone, and scipy's to round-off."""
    import scipy.linalg

    from consensus_env.dynamics import _TAYLOR_THETA, expm_small

    scales = np.array([0.0, 1e-6, 1e-3, 0.04, 0.3, 1.0, 5.0])
    m = np.random.default_rng(3).normal(size=(scales.size, 6, 6)) * scales[:, None, None]
    got = expm_small(m)
    for k in range(scales.size):
        np.testing.assert_array_equal(got[k], expm_small(m[k:k + 1])[0])
    ref = scipy.linalg.expm(m)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    # at each degree's largest norm (the worst truncation it is chosen for) still round-off accurate
    rng = np.random.default_rng(4)
    for theta in _TAYLOR_THETA[2:17]:
        a = rng.normal(size=(6, 6))
        a *= theta / np.abs(a).sum(axis=0).max()  # 1-norm = theta
        err = np.abs(expm_small(a[None])[0] - scipy.linalg.expm(a)).max()
        assert err <= 2e-15 * np.abs(scipy.linalg.expm(a)).max(), (theta, err)


def test_zoh_of_a_wildly_unstable_plant_overflows_quietly() -> None:
    """An exponent that overflows gives non-finite Phi without a warning (as scipy's does); the
    exact core then flags the row diverged on its first step and keeps a finite state."""
    import warnings

    from consensus_env.dynamics import zoh_discretise

    graph = make_graph("line", 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        phi, _ = zoh_discretise(np.array([[[1e4, 0.0], [0.0, -1.0]]]), 1.0)
        assert not np.all(np.isfinite(phi))
        for backend in ("numpy", "numba") if kernels.AVAILABLE else ("numpy",):
            core = ConsensusCore(graph, batch_size=2, dt=1.0, method="exact", backend=backend)
            wild = core_sample(np.array([1e4, 1.0, 1.0]) * -1.0, np.ones(4))
            tame = core_sample(np.ones(3), np.full(4, 0.1))
            core.reset_rows(np.arange(2), np.ones((2, 3)), [wild, tame])
            assert core.step(np.zeros((2, 3))).tolist() == [True, False]
            assert np.all(np.isfinite(core.x)) and np.all(np.isfinite(core.r))


def core_sample(alpha: np.ndarray, beta: np.ndarray) -> Any:
    from consensus_env.coefficients import CoefficientSample

    z = np.zeros(0)
    return CoefficientSample(alpha, beta, z, z, np.zeros((alpha.size, 0)), np.zeros((beta.size, 0)))


@needs_numba
def test_post_step_values_do_not_depend_on_what_else_it_computes() -> None:
    """The clip and metrics of the post-step pass are the same bits with and without the reward
    (the environments' reset computes them without, their step with), and the reward and metrics
    of the clipped state are those of the same pass on it unclipped (bound inf)."""
    rng = np.random.default_rng(3)
    for dtype in ("float64", "float32"):
        x = (rng.normal(size=(5, 9)) * 1e3).astype(dtype)
        r = rng.normal(size=(5, 9)).astype(dtype)
        a = rng.uniform(-1, 1, (5, 9))
        x0m = rng.normal(size=(5, 1))
        with_reward = kernels.post_step(x, r, a, x0m, 500.0, 0.01, True)
        without = kernels.post_step(x, r, None, x0m, 500.0, 0.01, False)
        xc2, rc2 = np.clip(x, -500.0, 500.0), np.clip(r, -500.0, 500.0)
        again = kernels.post_step(xc2, rc2, a, x0m, np.inf, 0.01, True)
        for got, want in ((with_reward.xc, without.xc), (with_reward.rc, without.rc), (with_reward.xc, xc2),
                          (with_reward.rc, rc2), (with_reward.rewards, again.rewards),
                          *zip(with_reward.metrics, without.metrics, strict=True),
                          *zip(with_reward.metrics, again.metrics, strict=True)):
            np.testing.assert_array_equal(got, want)


# ----------------------------------------------------------------------------- fused environment step
#: The action layouts of the environments (each a compiled variant of the fused step): the SB3
#: adapter's ``(B n, 1)`` agent rows with float32 rewards, its float32 (SB3's) or float64 actions,
#: and every other shell's ``(B, n)`` float64 actions with float64 rewards.
LAYOUTS = {"sb3": (True, "float32"), "sb3-float64-actions": (True, "float64"), "envs": (False, "float64")}


@needs_numba
@pytest.mark.slow  # (it compiles the fused step of every layout and observation dtype: a minute on 2 cores)
@given(scenarios(), st.integers(1, 5), st.sampled_from(["float64", "float32"]), st.booleans(), st.booleans(),
       st.booleans(), st.sampled_from([3.0, 50.0, 1e6]), st.sampled_from(sorted(LAYOUTS)),
       st.integers(0, 2**16))
def test_property_fused_env_step_equals_step_then_observe(sc: Scenario, batch: int, obs_dtype: str,
                                                          prev: bool, time_feature: bool, graph_obs: bool,
                                                          bound: float, layout: str, seed: int) -> None:
    """BatchedConsensusEnv.step_observe's one compiled call (actions, core step, post-step pass,
    observations) against step() + observe(), bit for bit: every output and the state after, with
    out-of-range actions, time limits, resets and (small bounds) the divergence guard. With
    ``agent_rows`` (the SB3 adapter's layout) both paths take ``(B n, 1)`` actions and return the
    default layout's arrays reshaped to one row per agent, the rewards rounded to float32."""
    agent_rows, act_dtype = LAYOUTS[layout]
    sc = sc.replace(divergence_bound=bound)
    kw: dict[str, Any] = {"batch_size": batch, "max_cycles": 7, "prev_action": prev,
                          "time_feature": time_feature, "graph_obs": graph_obs, "obs_dtype": obs_dtype}
    rew_dtype = np.float32 if agent_rows else np.float64
    fused, plain = (BatchedConsensusEnv(sc, agent_rows=agent_rows, reward_dtype=rew_dtype, **kw)
                    for _ in range(2))
    ref = BatchedConsensusEnv(sc, **kw)  # the default layout, two-call path
    plain._fused = ref._fused = None  # the two-call path
    for eng in (fused, plain, ref):
        eng.seed_rows(range(batch), [seed + b for b in range(batch)])
        eng.reset_rows(np.arange(batch))
    actions = np.random.default_rng(seed).uniform(-3, 3, (30, batch, sc.n_agents)).astype(act_dtype)
    handed_out: list[tuple[Any, Any]] = []
    rows = batch * sc.n_agents
    for a in actions:
        a_in = a.reshape(rows, 1) if agent_rows else a
        out_f, out_p, out_r = fused.step_observe(a_in), plain.step_observe(a_in), ref.step_observe(a)
        assert fused._fused is not None and out_f[5] == out_p[5] == out_r[5]
        obs_r, rew_r = ((out_r[0].reshape(rows, -1), out_r[1].reshape(-1).astype(np.float32)) if agent_rows
                        else out_r[:2])
        for vp, vr in zip(out_p[:5], (obs_r, rew_r, *out_r[2:5]), strict=True):
            np.testing.assert_array_equal(vp, vr)
            assert vp.shape == vr.shape
        for v, copy in handed_out:  # the last step's outputs (and state) are not overwritten by this one
            np.testing.assert_array_equal(v, copy)
        handed_out = [(v, v.copy()) for v in (*out_f[:5], fused.core.x, fused.core.r, fused.core.t)]
        for vf, vp in zip(out_f[:5], out_p[:5], strict=True):
            np.testing.assert_array_equal(vf, vp)
            assert vf.dtype == vp.dtype
        for name in ("x", "r", "t", "diverged"):
            np.testing.assert_array_equal(getattr(fused.core, name), getattr(plain.core, name))
        np.testing.assert_array_equal(fused.steps, plain.steps)
        np.testing.assert_array_equal(fused.prev_action, plain.prev_action)
        for key, v in fused.metrics().items():
            np.testing.assert_array_equal(v, plain.metrics()[key])
        ended = np.flatnonzero(out_f[4])
        for eng in (fused, plain, ref):
            eng.reset_rows(ended)


@needs_numba
def test_fused_env_step_names_a_non_finite_action_and_changes_nothing() -> None:
    eng = BatchedConsensusEnv("paper-a", batch_size=2)
    eng.reset_rows(np.arange(2))
    eng.step_observe(np.full((2, 3), 0.5))  # (the fused step's scratch now holds this step)
    x, t = eng.core.x, eng.core.t
    before = (eng.observe(), eng.prev_action.copy(), eng.metrics(), eng.state(0))
    a = np.full((2, 3), -0.5)
    a[1, 2] = np.inf  # row 0 is fine: it is not written either
    with pytest.raises(InvalidActionError, match="environment 1, agent_2"):
        eng.step_observe(a)
    rows = BatchedConsensusEnv("paper-a", batch_size=2, agent_rows=True)  # the SB3 adapter's layout
    rows.reset_rows(np.arange(2))
    with pytest.raises(InvalidActionError, match="environment 1, agent_2"):
        rows.step_observe(a.reshape(6, 1))
    assert eng.core.x is x and eng.core.t is t and eng.steps.tolist() == [1, 1]
    after = (eng.observe(), eng.prev_action, eng.metrics(), eng.state(0))
    for u, v in zip(before, after, strict=True):
        if isinstance(u, dict) and isinstance(v, dict):
            for p, q in zip(u.values(), v.values(), strict=True):
                np.testing.assert_array_equal(p, q)
        else:
            np.testing.assert_array_equal(u, v)


@needs_numba
def test_env_constants_reach_the_kernel_by_name() -> None:
    """The fused step's constants travel as one array in EnvConstants' field order and come back
    by name in the kernel (compiled._env_constants, called here from Python)."""
    from consensus_env.backends import EnvConstants, compiled

    rng = np.random.default_rng(0)
    for _ in range(5):
        bound, cost, horizon = (float(v) for v in rng.uniform(0, 100, 3))
        c = EnvConstants(bound, cost, horizon, int(rng.integers(1, 1000)), float(rng.uniform(0, 10)),
                         bool(rng.integers(2)), bool(rng.integers(2)))
        got = compiled._env_constants(np.array(c, dtype=np.float64))
        assert tuple(got) == tuple(c) and got._fields == c._fields


@needs_numba
def test_fused_step_follows_a_max_cycles_change() -> None:
    """A max_cycles change mid-episode reaches the fused step (it is bound again with the new
    constants): the truncation and the time feature follow it, as in the composed numpy step."""
    envs = [BatchedConsensusEnv("time-varying", batch_size=2, max_cycles=10, time_feature=True,
                                prev_action=True, obs_dtype=np.float64, backend=be)
            for be in ("numba", "numpy")]
    for env in envs:
        env.seed_rows(range(2), [1, 2])
        env.reset_rows(np.arange(2))
    a = np.random.default_rng(1).uniform(-1, 1, (8, 2, envs[0].n))
    for k in range(8):
        if k == 3:
            for env in envs:
                env.max_cycles = 6
        (o0, r0, _, tr0, _, _), (o1, r1, _, tr1, _, _) = (env.step_observe(a[k]) for env in envs)
        assert type(envs[0]._fused).__name__ == "FusedEnvStep" and envs[1]._fused is None
        np.testing.assert_array_equal(tr0, tr1)
        assert tr0.all() == (k + 1 >= 6)
        np.testing.assert_allclose(o0, o1, rtol=1e-11, atol=1e-12)
        horizon = (10 if k < 3 else 6) * 0.01  # the time feature: min(t, horizon) / horizon
        np.testing.assert_allclose(o0[..., -1], min((k + 1) * 0.01, horizon) / horizon, rtol=1e-15)
        np.testing.assert_allclose(r0, r1, rtol=1e-11, atol=1e-12)


@needs_numba
def test_compiling_rebinds_no_module_attribute() -> None:
    """The kernels are compiled functions from the start: compiling every body (and the adaptive
    controller's law) leaves every attribute of the modules involved as it was."""
    import baselines.adaptive
    import baselines.adaptive_compiled
    from consensus_env.backends import compiled

    modules = (kernels, compiled, baselines.adaptive, baselines.adaptive_compiled)
    before = [dict(vars(m)) for m in modules]
    for name in compiled.BODIES:
        for parallel in (False, True):
            kernels._jit(name, parallel)
    baselines.adaptive._law()
    for m, was in zip(modules, before, strict=True):
        now = vars(m)
        changed = [k for k in was if k != "_kernels" and now.get(k) is not was[k]]
        assert changed == [], (m.__name__, changed)
    assert all(type(getattr(compiled, h)).__name__ == "CPUDispatcher"
               for h in ("_stage", "_rk4_rows", "_post_row", "_env_finish_row", "_env_constants"))
