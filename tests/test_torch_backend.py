"""The torch backend against the numpy reference (CPU; GPU if visible): the array-generic dynamics
on tensors, the core's step, and the engine and the TorchRL env on ``backend="torch"``."""

from __future__ import annotations

import copy
import pickle
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consensus_env import dynamics
from consensus_env.core import ConsensusCore
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.scenarios import Scenario, make_scenario

torch = pytest.importorskip("torch")
from consensus_env.backends import torch as torch_backend  # noqa: E402

torch.set_num_threads(1)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
FAMILIES = ["line", "ring", "star", "complete", "erdos-renyi", "small-world", "scale-free", "grid"]


def pair(sc: Scenario, batch: int, device: str, dtype: str, **kw: Any) -> tuple[ConsensusCore, ConsensusCore]:
    args: dict[str, Any] = {"batch_size": batch, "dt": kw.pop("dt", 0.05), "xi": sc.xi_array(),
                            "variation": sc.variation, "amplitude": sc.amplitude if sc.time_varying else 0.0,
                            "divergence_bound": sc.divergence_bound, "dtype": np.dtype(dtype), **kw}
    ref = ConsensusCore(sc.graph, backend="numpy", kernel="sparse", **args)
    tc = ConsensusCore(sc.graph, backend="torch", device=device, **args)
    assert tc.method == ref.method and tc.backend == "torch" and tc.kernel == "sparse"
    return ref, tc


def reset(cores: tuple[ConsensusCore, ...], sc: Scenario, seed: int) -> None:
    rng = np.random.default_rng(seed)
    b = cores[0].batch_size
    draws = [sc.sample(rng) for _ in range(b)]
    for core in cores:
        core.reset_rows(np.arange(b), np.stack([d[0] for d in draws]), [d[1] for d in draws])


def close(ref: ConsensusCore, tc: ConsensusCore, rtol: float) -> None:
    scale = max(1.0, float(np.abs(ref.x).max()), float(np.abs(ref.r).max()))
    np.testing.assert_array_equal(tc.diverged, ref.diverged)
    np.testing.assert_array_equal(tc.t, ref.t)
    np.testing.assert_allclose(tc.x, ref.x, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(tc.r, ref.r, rtol=rtol, atol=rtol * scale)
    assert tc.x.dtype == ref.x.dtype and isinstance(tc.x, np.ndarray)


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    variation = draw(st.sampled_from(["constant", "sinusoidal", "smooth-random"]))
    return make_scenario("constant" if variation == "constant" else "time-varying",
                         graph=draw(st.sampled_from(FAMILIES)), n_agents=draw(st.integers(3, 10)),
                         graph_seed=draw(st.integers(0, 20)), variation=variation,
                         amplitude=draw(st.floats(0.05, 0.8)), frequency=draw(st.floats(0.5, 5.0)))


# ----------------------------------------------------------------------------- the generic functions
def _torch_nsum(graph: Any) -> Any:
    row, col = torch.as_tensor(graph.row.copy()), torch.as_tensor(graph.col.copy())

    def nsum(x: Any, w: Any) -> Any:  # an independent neighbour sum: index_add over the edges
        return torch.zeros_like(x).index_add_(1, row, w * x[:, col])

    return nsum


@given(sc=scenarios(), batch=st.integers(1, 4), seed=st.integers(0, 2**16),
       dtype=st.sampled_from(["float64", "float32"]))
@settings(max_examples=30)
def test_property_dynamics_functions_on_tensors_match_numpy(sc: Scenario, batch: int, seed: int,
                                                             dtype: str) -> None:
    """plant_rhs, reference_rhs, coefficients_at, within_bound and guard: torch tensors (float64 and
    float32, CPU) give numpy's values to round-off, the coefficients against an independent
    sin(omega t + phi) evaluation."""
    rng = np.random.default_rng(seed)
    g = sc.graph
    core = ConsensusCore(g, batch_size=batch, dt=0.05, variation=sc.variation,
                         amplitude=sc.amplitude if sc.time_varying else 0.0, dtype=np.dtype(dtype),
                         backend="numpy", kernel="sparse", method="rk4")
    reset((core,), sc, seed)
    t = rng.uniform(0.0, 50.0, batch)
    arrays = core.coeffs.arrays()
    a_np, b_np = dynamics.coefficients_at(np, arrays, core.coeffs.amplitude, t)
    a_t, b_t = dynamics.coefficients_at(torch, dynamics.CoefficientArrays(*map(torch.as_tensor, arrays)),
                                        core.coeffs.amplitude, torch.as_tensor(t))
    tol = 1e-13 if dtype == "float64" else 1e-6
    np.testing.assert_allclose(a_t.numpy(), a_np, rtol=tol, atol=tol)
    np.testing.assert_allclose(b_t.numpy(), b_np, rtol=tol, atol=tol)
    c = core.coeffs
    if c.time_varying:  # independently: bar (1 + A sum_k w_k sin(omega_k t + phi_k))
        arg = c.omega[:, None, :] * t[:, None, None]
        want_a = c.alpha_bar * (1 + c.amplitude * (c.weight[:, None] * np.sin(arg + c.phase_alpha)).sum(-1))
        want_b = c.beta_bar * (1 + c.amplitude * (c.weight[:, None] * np.sin(arg + c.phase_beta)).sum(-1))
        np.testing.assert_allclose(a_np, want_a, rtol=10 * tol, atol=10 * tol)
        np.testing.assert_allclose(b_np, want_b, rtol=10 * tol, atol=10 * tol)
    x, u = rng.normal(size=(batch, g.n)).astype(dtype), rng.normal(size=(batch, g.n)).astype(dtype)

    def nsum_np(v: Any, w: Any) -> Any:
        return dynamics.coupling(g, v, w)

    nsum_t = _torch_nsum(g)
    want = dynamics.plant_rhs(nsum_np, x, u, a_np, b_np)
    got = dynamics.plant_rhs(nsum_t, *map(torch.as_tensor, (x, u, a_np, b_np)))
    np.testing.assert_allclose(got.numpy(), want, rtol=tol, atol=tol * float(np.abs(want).max()))
    xi_dir, xi_diag = core.xi_dir, core.xi_diag
    want = dynamics.reference_rhs(nsum_np, x, xi_dir, xi_diag)
    got = dynamics.reference_rhs(nsum_t, *map(torch.as_tensor, (x, xi_dir, xi_diag)))
    np.testing.assert_allclose(got.numpy(), want, rtol=tol, atol=tol * max(1.0, float(np.abs(want).max())))
    # the guard on a step with rows out of the bound, NaN, inf and rows diverged before
    x_new = rng.normal(scale=3.0, size=(batch, g.n)).astype(dtype)
    x_new[0, 0] = rng.choice([np.nan, np.inf, -np.inf, 50.0])
    r_new = rng.normal(size=(batch, g.n)).astype(dtype)
    was = rng.random(batch) < 0.5
    bound = 2.5
    cap = dynamics.guard_cap(bound, np.dtype(dtype))
    within = dynamics.within_bound(x_new, bound)
    np.testing.assert_array_equal(dynamics.within_bound(torch.as_tensor(x_new), bound).numpy(), within)
    np.testing.assert_array_equal(within, [bool(np.all(np.abs(row) <= bound)) for row in x_new])
    args = (x, r_new * 0.5, t, was, x_new, r_new, within, 0.05, cap)
    with np.errstate(invalid="ignore"):
        out_np = dynamics.guard(np, *args)
    out_t = dynamics.guard(torch, *(torch.as_tensor(a) if isinstance(a, np.ndarray) else a for a in args))
    for a, b in zip(out_np, out_t, strict=True):
        np.testing.assert_array_equal(b.numpy(), a)
    x_g, _, t_g, div_g, newly = out_np
    for k in range(batch):  # the rule, row by row
        if was[k]:
            assert np.array_equal(x_g[k], x[k]) and t_g[k] == t[k] and div_g[k] and not newly[k]
        else:
            assert newly[k] == (not within[k]) and t_g[k] == t[k] + 0.05 and div_g[k] == newly[k]
            clipped = np.clip(x_new[k], -cap, cap)
            np.testing.assert_array_equal(x_g[k], x[k] if np.isnan(clipped).any() else clipped)
    assert np.all(np.isfinite(x_g) | np.isnan(x))


# ----------------------------------------------------------------------------- the core's step
@pytest.mark.parametrize("device", DEVICES)
@given(sc=scenarios(), batch=st.integers(1, 4), substeps=st.integers(1, 2), seed=st.integers(0, 2**16),
       dtype=st.sampled_from(["float64", "float32"]), exact=st.booleans())
@settings(max_examples=20)
def test_property_torch_matches_numpy(device: str, sc: Scenario, batch: int, substeps: int, seed: int,
                                      dtype: str, exact: bool) -> None:
    method = "exact" if exact and not sc.time_varying else "rk4"
    ref, tc = pair(sc, batch, device, dtype, method=method, substeps=substeps)
    reset((ref, tc), sc, seed)
    u = np.random.default_rng(seed).uniform(-2, 2, (30, batch, sc.n_agents))
    for k in range(30):
        ref.step(u[k])
        tc.step(u[k])
    tol = 1e-11 if dtype == "float64" else 2e-5
    if device == "cuda" and dtype == "float32":
        tol = 1e-4
    close(ref, tc, tol)
    np.testing.assert_array_equal(tc.coefficients()[0], ref.coefficients()[0])


@pytest.mark.parametrize("device", DEVICES)
def test_divergence_guard_matches_numpy(device: str) -> None:
    sc = make_scenario("constant", graph="ring", n_agents=6, alpha_range=(-3.0, -2.0), divergence_bound=50.0)
    for method in ("exact", "rk4"):
        ref, tc = pair(sc, 3, device, "float64", method=method)
        reset((ref, tc), sc, 2)
        u = np.zeros((3, 6))
        u[1] = 40.0
        seen_r, seen_t = np.zeros(3, bool), np.zeros(3, bool)
        for _ in range(200):
            seen_r |= ref.step(u)
            seen_t |= tc.step(u)
        assert seen_r.all() and np.array_equal(seen_r, seen_t)
        close(ref, tc, 1e-11)
    for dtype in ("float64", "float32"):  # an overflow to inf in one step: clipped to the cap
        sc = make_scenario("paper-a", divergence_bound=1e300 if dtype == "float64" else 1e37)
        ref, tc = pair(sc, 2, device, dtype, method="rk4", dt=0.5)
        reset((ref, tc), sc, 0)
        u = np.array([[1e308, 0.0, 0.0], [0.0, 0.0, 0.0]])
        ref.step(u)
        tc.step(u)
        close(ref, tc, 1e-12 if dtype == "float64" else 1e-6)
        assert tc.diverged.tolist() == [True, False]
        assert np.all(np.isfinite(tc.x))


def test_validation_and_no_partial_update() -> None:
    g = make_graph("line", 3)
    with pytest.raises(InvalidParameterError, match="device"):
        ConsensusCore(g, batch_size=1, dt=0.1, backend="torch", device="not-a-device")
    with pytest.raises(InvalidParameterError, match="device"):
        ConsensusCore(g, batch_size=1, dt=0.1, backend="numpy", device="cpu")
    with pytest.raises(InvalidParameterError, match="kernel"):
        ConsensusCore(g, batch_size=1, dt=0.1, backend="torch", method="rk4", kernel="dense")
    core = ConsensusCore(g, batch_size=2, dt=0.1, backend="torch", device="cpu")
    with pytest.raises(InvalidParameterError, match="x0"):
        core.reset_rows(np.arange(2), np.zeros((2, 4)), [])
    sc = make_scenario("paper-a")
    reset((core,), sc, 0)
    x = core.x
    with pytest.raises(InvalidActionError, match="shape"):
        core.step(np.zeros((2, 4)))
    with pytest.raises(InvalidActionError, match="finite"):
        core.step(np.array([[0.0, np.inf, 0.0], [0.0, 0.0, 0.0]]))
    assert core.x is x and core.t.tolist() == [0.0, 0.0]
    stepper: Any = core.stepper
    assert stepper.device.type == "cpu"
    stepper = ConsensusCore(g, batch_size=1, dt=0.1, backend="torch").stepper
    assert stepper.device == torch_backend.default_device()


@pytest.mark.parametrize("device", DEVICES)
def test_link_state_matches_numpy(device: str) -> None:
    """set_link_state on the torch core: the same lost links as the numpy core, step by step, with
    the links switching every few steps (Markov-like pattern drawn here)."""
    sc = make_scenario("time-varying", graph="small-world", n_agents=12, graph_seed=3)
    ref, tc = pair(sc, 3, device, "float64", method="rk4")
    reset((ref, tc), sc, 5)
    rng = np.random.default_rng(5)
    u = rng.uniform(-1, 1, (40, 3, 12))
    e = sc.graph.num_directed_edges
    for k in range(40):
        if k % 5 == 0:
            up = (rng.random((3, e)) < 0.7).astype(np.float64)
            for core in (ref, tc):
                core.set_link_state(up if k < 30 else None)
        if k == 20:  # a reset in between: the device copies of the coefficients follow it
            reset((ref, tc), sc, 6)
        ref.step(u[k])
        tc.step(u[k])
    close(ref, tc, 1e-11)


def test_copy_and_pickle_continue_bit_for_bit() -> None:
    sc = make_scenario("time-varying", n_agents=7)
    _, tc = pair(sc, 2, "cpu", "float64", method="rk4")
    reset((tc,), sc, 1)
    u = np.random.default_rng(1).uniform(-1, 1, (10, 2, 7))
    for k in range(5):
        tc.step(u[k])
    copies = [copy.deepcopy(tc), pickle.loads(pickle.dumps(tc))]
    for k in range(5, 10):
        for core in (tc, *copies):
            core.step(u[k])
    for c in copies:
        np.testing.assert_array_equal(c.x, tc.x)
        np.testing.assert_array_equal(c.r, tc.r)


# ----------------------------------------------------------------------------- the environments
@pytest.mark.parametrize(("name", "kw"), [("time-varying", {}), ("paper-a", {"method": "exact"}),
                                          ("time-varying", {"link_model": "markov", "reward": "log_error"}),
                                          ("antagonistic", {"scale_free": True, "prev_action": True})])
def test_engine_on_the_torch_backend_matches_numpy(name: str, kw: dict[str, Any]) -> None:
    """BatchedConsensusEnv(backend="torch"): the numpy backend's observations, rewards, flags and
    metrics to round-off over episodes with resets."""
    envs = [BatchedConsensusEnv(name, batch_size=3, max_cycles=15, obs_dtype=np.float64, backend=be, **kw)
            for be in ("numpy", "torch")]
    assert envs[1].core.backend == "torch"
    for env in envs:
        env.seed_rows(range(3), [4, 5, 6])
        env.reset_rows(np.arange(3))
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-1.5, 1.5, (3, envs[0].n))
        (o0, r0, te0, tr0, d0, _), (o1, r1, te1, tr1, _, _) = (env.step_observe(a) for env in envs)
        np.testing.assert_allclose(o1, o0, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(r1, r0, rtol=1e-10, atol=1e-10)
        assert np.array_equal(te0, te1) and np.array_equal(tr0, tr1)
        for k, v in envs[0].metrics().items():
            np.testing.assert_allclose(envs[1].metrics()[k], v, rtol=1e-10, atol=1e-10)
        if d0.any():
            for env in envs:
                env.reset_rows(np.flatnonzero(d0))


def test_torchrl_env_steps_its_core_in_torch() -> None:
    pytest.importorskip("torchrl")
    from consensus_env.wrappers.torchrl import ConsensusTorchEnv

    envs = [ConsensusTorchEnv("time-varying", num_envs=2, max_cycles=8, backend=be)
            for be in ("numpy", "torch")]
    stepper: Any = envs[1].core.stepper
    assert envs[1].core.backend == "torch" and stepper.device.type == "cpu"
    tds = []
    for env in envs:
        env.set_seed(3)
        torch.manual_seed(0)  # the same random actions
        tds.append(env.rollout(12, break_when_any_done=False))
    for key in [("agents", "observation"), ("next", "agents", "reward"), ("next", "done")]:
        np.testing.assert_allclose(tds[1][key].numpy(), tds[0][key].numpy(), rtol=1e-5, atol=1e-6)
