"""The torch backend of the batched core against the numpy reference path (CPU; GPU if visible)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from consensus_env.core import ConsensusCore
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.scenarios import Scenario, make_scenario

torch = pytest.importorskip("torch")
from consensus_env.backends.torch import TorchConsensusCore  # noqa: E402

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
FAMILIES = ["line", "ring", "star", "complete", "erdos-renyi", "small-world", "scale-free", "grid"]


def pair(sc: Scenario, batch: int, device: str, dtype: str, **kw: Any
         ) -> tuple[ConsensusCore, TorchConsensusCore]:
    args: dict[str, Any] = {"batch_size": batch, "dt": kw.pop("dt", 0.05), "xi": sc.xi_array(),
                            "variation": sc.variation, "amplitude": sc.amplitude if sc.time_varying else 0.0,
                            "divergence_bound": sc.divergence_bound, **kw}
    ref = ConsensusCore(sc.graph, backend="numpy", kernel="sparse", dtype=np.dtype(dtype), **args)
    tc = TorchConsensusCore(sc.graph, device=device, dtype=getattr(torch, dtype), **args)
    assert tc.method == ref.method
    return ref, tc


def reset(cores: tuple[Any, ...], sc: Scenario, seed: int) -> None:
    rng = np.random.default_rng(seed)
    b = cores[0].batch_size
    draws = [sc.sample(rng) for _ in range(b)]
    for core in cores:
        core.reset_rows(np.arange(b), np.stack([d[0] for d in draws]), [d[1] for d in draws])


def close(ref: ConsensusCore, tc: TorchConsensusCore, rtol: float) -> None:
    st_ = tc.numpy_state()
    scale = max(1.0, float(np.abs(ref.x).max()), float(np.abs(ref.r).max()))
    np.testing.assert_array_equal(st_["diverged"], ref.diverged)
    np.testing.assert_allclose(st_["t"], ref.t, rtol=1e-15)
    np.testing.assert_allclose(st_["x"], ref.x, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(st_["r"], ref.r, rtol=rtol, atol=rtol * scale)


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    variation = draw(st.sampled_from(["constant", "sinusoidal", "smooth-random"]))
    return make_scenario("constant" if variation == "constant" else "time-varying",
                         graph=draw(st.sampled_from(FAMILIES)), n_agents=draw(st.integers(3, 10)),
                         graph_seed=draw(st.integers(0, 20)), variation=variation,
                         amplitude=draw(st.floats(0.05, 0.8)), frequency=draw(st.floats(0.5, 5.0)))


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
        tc.step(torch.as_tensor(u[k]))
    tol = 1e-11 if dtype == "float64" else 2e-5
    if device == "cuda" and dtype == "float32":
        tol = 1e-4
    close(ref, tc, tol)
    a_ref, b_ref = ref.coefficients()
    a_t, b_t = tc.coefficients()
    np.testing.assert_allclose(a_t.cpu().numpy(), a_ref, rtol=10 * tol)
    np.testing.assert_allclose(b_t.cpu().numpy(), b_ref, rtol=10 * tol)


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
            seen_t |= tc.step(u).cpu().numpy()
        assert seen_r.all() and np.array_equal(seen_r, seen_t)
        close(ref, tc, 1e-11)
    ref, tc = pair(make_scenario("paper-a"), 2, device, "float64", method="rk4", dt=0.5)
    reset((ref, tc), make_scenario("paper-a"), 0)
    u = np.array([[1e300, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ref.step(u)
    tc.step(u)
    close(ref, tc, 1e-12)
    assert tc.numpy_state()["diverged"].tolist() == [True, False]
    assert np.all(np.isfinite(tc.numpy_state()["x"]))


def test_validation_and_no_partial_update() -> None:
    g = make_graph("line", 3)
    with pytest.raises(InvalidParameterError, match="dtype"):
        TorchConsensusCore(g, batch_size=1, dt=0.1, dtype=torch.int32)
    with pytest.raises(InvalidParameterError, match="device"):
        TorchConsensusCore(g, batch_size=1, dt=0.1, device="not-a-device")
    with pytest.raises(InvalidParameterError, match="dt"):
        TorchConsensusCore(g, batch_size=1, dt=0.0, device="cpu")
    core = TorchConsensusCore(g, batch_size=2, dt=0.1, device="cpu")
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
    assert core.device.type == "cpu" and core.x.device.type == "cpu"


@pytest.mark.parametrize("device", DEVICES)
def test_link_state_matches_numpy(device: str) -> None:
    """set_link_state on the torch core: the same lost links as the numpy core, step by step, with
    the links switching every few steps (Markov-like pattern drawn here), and the validation."""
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
        ref.step(u[k])
        tc.step(u[k])
    close(ref, tc, 1e-11)
    tc.set_link_state(np.zeros((3, e)))
    np.testing.assert_array_equal(tc.coefficients()[1].cpu().numpy(), 0.0)  # every link down: beta = 0
    with pytest.raises(InvalidParameterError, match="link_up"):
        tc.set_link_state(np.full((3, e), 2.0))
    _, exact_tc = pair(make_scenario("constant", graph="ring", n_agents=4), 1, device, "float64",
                               method="exact")
    with pytest.raises(InvalidParameterError, match="exact"):
        exact_tc.set_link_state(np.ones((1, 8)))
