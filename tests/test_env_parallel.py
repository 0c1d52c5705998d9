"""The PettingZoo env (parallel native, AEC by conversion): PettingZoo's own test suite, the
observation layout, rewards and episode ends against independent computations, errors."""

from __future__ import annotations

import functools
import inspect
import types
import warnings
from typing import Any

import gymnasium
import networkx as nx
import numpy as np
import pettingzoo
import pytest
import scipy.linalg
from pettingzoo import AECEnv, ParallelEnv

import consensus_env as ce
from consensus_env import metrics
from consensus_env.envs import consensus_v0
from consensus_env.errors import (
    EpisodeEndedError,
    InvalidActionError,
    InvalidParameterError,
    UnknownParameterError,
)

with warnings.catch_warnings():  # pettingzoo.test imports PettingZoo's deprecated classic envs
    warnings.simplefilter("ignore", DeprecationWarning)
    from pettingzoo.test import (
        api_test,
        bombardment_test,
        max_cycles_test,
        parallel_api_test,
        parallel_seed_test,
        state_test,
    )

PETTINGZOO_VERSION = tuple(int(part) for part in pettingzoo.__version__.split(".")[:2])

# Several scenarios, with their keyword arguments passed for real (checked in test_kwargs_reach_env).
SCENARIOS: dict[str, dict[str, Any]] = {
    "paper-a": {"scenario": "paper-a"},
    "ring5": {"scenario": "constant", "graph": "ring", "n_agents": 5, "prev_action": True},
    "small-world-tv": {"scenario": "time-varying", "graph": "small-world", "n_agents": 8,
                       "graph_params": {"k": 4, "p": 0.3}, "time_feature": True, "reward": "shared"},
    "ring6-graph-obs": {"scenario": "constant", "graph": "ring", "n_agents": 6, "graph_obs": True,
                        "obs_dtype": np.float64},
}


def recorded(fn: Any, *args: Any, **kwargs: Any) -> list[str]:
    """Run ``fn`` and return the messages of every warning it emitted."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    return [str(w.message) for w in caught]


# ---------------------------------------------------------------------------- PettingZoo's suite
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_pettingzoo_suite(name: str) -> None:
    kw = SCENARIOS[name]
    par = functools.partial(consensus_v0.parallel_env, max_cycles=60, **kw)
    aec = functools.partial(consensus_v0.env, max_cycles=60, **kw)
    assert isinstance(par(), ParallelEnv) and isinstance(aec(), AECEnv)
    assert recorded(parallel_api_test, par(), num_cycles=100) == []
    # (the runtime floor's test utilities: parallel_seed_test has no num_cycles before 1.24.1, and
    # bombardment_test checks the return value of step(), None, before 1.28)
    has_cycles = "num_cycles" in inspect.signature(parallel_seed_test).parameters
    seed_cycles = {"num_cycles": 100} if has_cycles else {}
    assert recorded(parallel_seed_test, par, **seed_cycles) == []
    assert recorded(api_test, aec(), num_cycles=100) == []
    if PETTINGZOO_VERSION >= (1, 28):
        assert recorded(bombardment_test, aec(), cycles=40) == []
    assert recorded(state_test, aec(), par()) == []
    module = types.SimpleNamespace(parallel_env=functools.partial(consensus_v0.parallel_env, **kw),
                                   env=functools.partial(consensus_v0.env, **kw))
    assert recorded(max_cycles_test, module) == []


def test_max_cycles_test_on_the_module_itself() -> None:
    assert recorded(max_cycles_test, consensus_v0) == []


def test_kwargs_reach_env() -> None:
    e = consensus_v0.parallel_env(**SCENARIOS["small-world-tv"])
    assert e.scenario.name == "time-varying" and e.scenario.graph.name == "small-world"
    assert e.scenario.n_agents == 8 and e.scenario.time_varying and e.core.method == "rk4"
    assert e.observation_builder.time_feature and not e.observation_builder.prev_action
    e = consensus_v0.parallel_env(**SCENARIOS["ring5"])
    assert e.scenario.graph.n == 5 and e.scenario.graph.m == 5 and e.observation_builder.prev_action
    assert e.observation_space("agent_0").shape == (3 + 3 * 2 + 1,)


def test_metadata_and_module_conventions() -> None:
    e = ce.parallel_env()
    assert e.metadata["name"] == "consensus_v0"
    assert e.metadata["render_modes"] == ["human", "rgb_array"]
    assert e.metadata["is_parallelizable"] is True
    assert e.possible_agents == ["agent_0", "agent_1", "agent_2"]
    for a in e.possible_agents:
        assert e.observation_space(a) is e.observation_space(a)
        assert e.action_space(a) is e.action_space(a)
        assert e.action_space(a) == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert e.action_space("agent_0") is not e.action_space("agent_1")  # seeded separately
    aec = ce.env()
    assert aec.unwrapped.__class__ is consensus_v0.ConsensusParallelEnv
    assert isinstance(consensus_v0.raw_env(), AECEnv)


def test_contract_attributes_on_both_forms() -> None:
    for env in (ce.parallel_env("paper-b", dt=0.02, max_cycles=77),
                ce.env("paper-b", dt=0.02, max_cycles=77).unwrapped):
        assert env.scenario == ce.make_scenario("paper-b")
        assert env.dt == 0.02 and env.max_cycles == 77 and env.u_max == 10.0
        assert isinstance(env.observation_builder, ce.observations.LocalObservation)
        assert env.core.batch_size == 1 and env.core.graph == env.scenario.graph


# ---------------------------------------------------------------------------- dynamics and reward
def _line_laplacian() -> np.ndarray:
    return nx.laplacian_matrix(nx.path_graph(3)).toarray().astype(float)


def test_one_step_matches_expm_and_reward_formula() -> None:
    # paper-a, u_max overridden: x1 = e^{A dt} x0 + int_0^dt e^{As} ds u, r1 = e^{-L dt} x0.
    dt, u_max = 0.05, 2.5
    env = ce.parallel_env("paper-a", dt=dt, u_max=u_max, obs_dtype=np.float64, control_cost=0.3)
    obs, _ = env.reset(seed=3)
    a = np.array([0.5, -2.0, 0.25])  # -2 is clipped to -1
    obs, rew, *_ = env.step({f"agent_{i}": np.array([a[i]]) for i in range(3)})
    big = np.zeros((6, 6))
    big[:3, :3] = np.array([[-1.0, 1.0, 0.0], [1.0, -2.0, 1.0], [0.0, 1.0, -1.0]]) * dt
    big[:3, 3:] = np.eye(3) * dt
    em = scipy.linalg.expm(big)
    x0 = np.array([0.2, 0.4, 1.2])
    a_clip = np.clip(a, -1, 1)
    x1 = em[:3, :3] @ x0 + em[:3, 3:] @ (u_max * a_clip)
    r1 = scipy.linalg.expm(-_line_laplacian() * dt) @ x0
    for i in range(3):
        o = obs[f"agent_{i}"]
        np.testing.assert_allclose(o[:3], [x1[i], r1[i], x1[i] - r1[i]], rtol=1e-12, atol=1e-15)
        expected = -((x1[i] - r1[i]) ** 2) - 0.3 * a_clip[i] ** 2
        assert rew[f"agent_{i}"] == pytest.approx(expected, rel=1e-10, abs=1e-15)
    np.testing.assert_allclose(env.state(), np.concatenate([x1, r1]), rtol=1e-12)


def test_shared_reward_is_global_disagreement() -> None:
    env = ce.parallel_env("constant", graph="ring", n_agents=5, reward="shared", obs_dtype=np.float64)
    env.reset(seed=0)
    acts = {a: np.array([0.1 * k]) for k, a in enumerate(env.agents)}
    obs, rew, *_ = env.step(acts)
    x = np.array([obs[a][0] for a in env.possible_agents])
    u = 0.1 * np.arange(5)
    expected = -np.sum((x - x.mean()) ** 2) / 5 - 0.01 * np.sum(u**2) / 5
    for a in env.possible_agents:
        assert rew[a] == pytest.approx(expected, rel=1e-10)


def test_infos_carry_metrics() -> None:
    env = ce.parallel_env("constant", graph="ring", n_agents=6, obs_dtype=np.float64)
    obs, infos = env.reset(seed=5)
    x0 = np.array([obs[a][0] for a in env.possible_agents])
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs, _, _, _, infos = env.step({a: rng.uniform(-1, 1, 1) for a in env.agents})
    x = np.array([obs[a][0] for a in env.possible_agents])
    r = np.array([obs[a][1] for a in env.possible_agents])
    info = infos["agent_3"]
    assert info["t"] == pytest.approx(0.04)
    assert info["diverged"] is False
    assert info["disagreement"] == pytest.approx(float(metrics.disagreement(x)), rel=1e-12)
    assert info["tracking_error"] == pytest.approx(float(np.sqrt(np.sum((x - r) ** 2))), rel=1e-12)
    assert info["final_error"] == pytest.approx(float(np.max(np.abs(x - x0.mean()))), rel=1e-12)


def test_prev_action_and_time_feature() -> None:
    env = ce.parallel_env("paper-a", max_cycles=8, prev_action=True, time_feature=True)
    obs, _ = env.reset(seed=0)
    sl = env.observation_builder.slices
    assert obs["agent_1"][sl["prev_u"]] == 0.0 and obs["agent_1"][sl["time"]] == 0.0
    for k in range(1, 9):
        obs, *_ = env.step({"agent_0": [0.5], "agent_1": [-3.0], "agent_2": [0.0]})
        assert obs["agent_1"][sl["prev_u"]][0] == -1.0  # clipped
        assert obs["agent_0"][sl["prev_u"]][0] == 0.5
        assert obs["agent_2"][sl["time"]][0] == pytest.approx(k / 8, rel=1e-6)


def test_state_layout() -> None:
    env = ce.parallel_env("constant", n_agents=7, graph="ring")
    obs, _ = env.reset(seed=1)
    s = env.state()
    assert s.shape == (14,) and env.state_space.contains(s)
    np.testing.assert_array_equal(s[:7], [obs[a][0] for a in env.possible_agents])
    np.testing.assert_array_equal(s[7:], [obs[a][1] for a in env.possible_agents])


# ---------------------------------------------------------------------------- locality and size
@pytest.mark.parametrize("n", [5, 10, 40])
def test_observation_size_independent_of_n_on_a_ring(n: int) -> None:
    env = ce.parallel_env("constant", graph="ring", n_agents=n)
    assert env.observation_space("agent_0").shape == (9,)  # 3 + 3 D with D = 2
    obs, _ = env.reset(seed=0)
    assert {o.shape for o in obs.values()} == {(9,)}


@pytest.mark.parametrize(("graph", "params"), [("ring", {}), ("small-world", {"k": 4, "p": 0.3}),
                                               ("erdos-renyi", {"p": 0.4})])
def test_locality(graph: str, params: dict[str, Any]) -> None:
    """Agent i's observation changes when a neighbour's state changes, never for a non-neighbour."""
    n = 8
    base = np.linspace(0.1, 0.8, n)
    env0 = ce.parallel_env("constant", graph=graph, n_agents=n, graph_params=params, x0=base)
    ref, _ = env0.reset(seed=0)
    g = env0.scenario.graph.to_networkx()
    for j in range(n):
        x0 = base.copy()
        x0[j] += 1.0
        env = ce.parallel_env("constant", graph=graph, n_agents=n, graph_params=params, x0=x0)
        obs, _ = env.reset(seed=0)
        for i in range(n):
            same = np.array_equal(obs[f"agent_{i}"], ref[f"agent_{i}"])
            assert same == (i != j and not g.has_edge(i, j)), (i, j)


def test_graph_obs_fields_match_networkx() -> None:
    xi = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]  # one per undirected edge of the 6-ring, in edge order
    env = ce.parallel_env("constant", graph="ring", n_agents=6, graph_obs=True, xi=xi)
    obs, _ = env.reset(seed=0)
    sl = env.obs_slices
    g = nx.cycle_graph(6)
    edges = [tuple(e) for e in env.scenario.graph.edges.tolist()]
    weight = {frozenset(e): w for e, w in zip(edges, xi, strict=True)}
    for i in range(6):
        o = obs[f"agent_{i}"]
        nbrs = sorted(g.neighbors(i))
        np.testing.assert_array_equal(o[sl["nbr_index"]], nbrs)
        np.testing.assert_allclose(o[sl["edge_weight"]], [weight[frozenset((i, j))] for j in nbrs])
        assert o[sl["agent_index"]][0] == i
        assert env.observation_space(f"agent_{i}").contains(o)


# ---------------------------------------------------------------------------- episode end
def test_truncation_at_max_cycles_and_step_after_end() -> None:
    env = ce.parallel_env("paper-c", max_cycles=5)
    env.reset(seed=0)
    for k in range(5):
        _, _, term, trunc, _ = env.step({a: [0.0] for a in env.agents})
        assert all(v == (k == 4) for v in trunc.values()) and not any(term.values())
    assert env.agents == []
    with pytest.raises(EpisodeEndedError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == env.possible_agents


@pytest.mark.parametrize("kw", [
    {"divergence_bound": 5.0},  # a tiny bound
    {"u_max": 1e6},  # a large constant action
    {"u_max": 1e303, "divergence_bound": 1e300},  # |x| beyond float32 range: clipped to +-1e15
    {"u_max": 1e308, "dt": 1.0},  # the step overflows to inf: the core keeps the last finite x
])
def test_divergence_terminates_with_flag_and_finite_obs(kw: dict[str, Any]) -> None:
    env = ce.parallel_env("paper-d", max_cycles=500, **kw)
    env.reset(seed=0)
    steps = 0
    for steps in range(1, 500):  # noqa: B007 (read after the loop)
        obs, rew, term, trunc, infos = env.step({a: [1.0] for a in env.agents})
        if any(term.values()):
            break
    assert steps < 499 and all(term.values()) and not any(trunc.values())
    assert all(info["diverged"] for info in infos.values())
    for a, o in obs.items():
        assert np.all(np.isfinite(o)) and env.observation_space(a).contains(o)
        assert np.isfinite(rew[a]) and np.isfinite(np.float32(rew[a]))
    assert np.all(np.isfinite(env.state())) and env.state_space.contains(env.state())
    assert env.core.diverged[0] and env.agents == []


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize(("action", "agent"), [
    (np.array([np.nan]), "agent_1"), (np.array([np.inf]), "agent_1"), (np.array([-np.inf]), "agent_2"),
    (np.zeros(2), "agent_1"), (np.zeros((1, 1)), "agent_2"), ("fast", "agent_0"), (None, "agent_1"),
])
def test_bad_action_raises_naming_agent(action: Any, agent: str) -> None:
    env = ce.parallel_env("paper-a")
    env.reset(seed=0)
    acts: dict[str, Any] = {a: np.zeros(1, np.float32) for a in env.agents}
    acts[agent] = action
    with pytest.raises(InvalidActionError, match=agent):
        env.step(acts)


@pytest.mark.parametrize("bad", [np.array([True]), np.True_, True, np.array([1 + 2j]), np.array(["1"])])
@pytest.mark.parametrize("others", ["arrays", "mixed"])
def test_one_action_rule_for_all_array_and_mixed_dicts(bad: Any, others: str) -> None:
    """Only real numbers are actions, whatever the other agents' actions are: a bool (or complex,
    or string) action is rejected naming its agent in an all-array dict (the batched conversion)
    and in a mixed dict (the per-agent conversion) alike, before anything changes."""
    env = ce.parallel_env("paper-a")
    env.reset(seed=0)
    acts: dict[str, Any] = ({a: np.zeros(1, np.float32) for a in env.agents} if others == "arrays"
                            else {"agent_0": 0.0, "agent_1": [0.0], "agent_2": np.float64(0.0)})
    acts["agent_1"] = bad
    state = env.state()
    with pytest.raises(InvalidActionError, match=r"agent_1.*real numbers"):
        env.step(acts)
    np.testing.assert_array_equal(env.state(), state)
    assert env._engine.steps.tolist() == [0]


def test_a_tensor_that_requires_grad_is_named_in_one_line() -> None:
    torch = pytest.importorskip("torch")
    env = ce.parallel_env("paper-a")
    env.reset(seed=0)
    acts: dict[str, Any] = {a: np.zeros(1, np.float32) for a in env.agents}
    acts["agent_2"] = torch.zeros(1, requires_grad=True)
    with pytest.raises(InvalidActionError, match=r"action for agent_2: .*tensor numpy cannot read.*detach"):
        env.step(acts)
    acts["agent_2"] = torch.zeros(1)  # a plain CPU tensor is read as numbers
    env.step(acts)
    twin = ce.parallel_env("paper-a")
    twin.reset(seed=0)
    twin.step({a: np.zeros(1, np.float32) for a in twin.agents})
    np.testing.assert_array_equal(env.state(), twin.state())


def test_spaces_of_an_unknown_agent_name_the_agents() -> None:
    env = ce.parallel_env("paper-a")
    for fn in (env.observation_space, env.action_space):
        with pytest.raises(InvalidParameterError, match=r"'bob' is not an agent.*'agent_0' .. 'agent_2'"):
            fn("bob")


def test_reset_options_are_accepted_as_pettingzoo_requires() -> None:
    """PettingZoo's API test calls reset(options={"options": 1}) and requires it to pass without a
    warning; the parallel env defines no options and ignores them, but refuses a non-dict."""
    env = ce.parallel_env("paper-a")
    a, _ = env.reset(seed=3, options={"options": 1})
    b, _ = env.reset(seed=3)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(InvalidParameterError, match="options: must be None or a dict"):
        env.reset(options=[1])  # type: ignore[arg-type]


def test_missing_and_unknown_agents_raise() -> None:
    env = ce.parallel_env("paper-a")
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="agent_2"):
        env.step({"agent_0": [0.0], "agent_1": [0.0]})
    with pytest.raises(InvalidActionError, match="agent_7"):
        env.step({"agent_0": [0.0], "agent_1": [0.0], "agent_2": [0.0], "agent_7": [0.0]})
    with pytest.raises(InvalidActionError, match="dict"):
        env.step([0.0, 0.0, 0.0])  # type: ignore[arg-type]
    # a scalar action is accepted
    env.step({"agent_0": 0.1, "agent_1": np.float32(0.2), "agent_2": [0.3]})


def test_aec_none_for_live_agent_raises() -> None:
    env = ce.env("paper-a")
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    env.step(np.zeros(1, np.float32))
    with pytest.raises(InvalidActionError, match="agent_2"):
        env.step(None)


def test_unknown_and_bad_keywords() -> None:
    with pytest.raises(UnknownParameterError, match="colour"):
        ce.parallel_env("paper-a", colour="red")
    with pytest.raises(UnknownParameterError, match="colour"):
        ce.env("paper-a", colour="red")
    for kw, name in [({"reward": "global"}, "reward"), ({"control_cost": -1.0}, "control_cost"),
                     ({"obs_dtype": np.int32}, "obs_dtype"), ({"max_cycles": 0}, "max_cycles"),
                     ({"render_mode": "ansi"}, "render_mode"), ({"prev_action": 1}, "prev_action"),
                     ({"dt": -0.1}, "dt"), ({"u_max": -1.0}, "u_max"), ({"method": "euler"}, "method")]:
        with pytest.raises(InvalidParameterError, match=name):
            ce.parallel_env("paper-a", **kw)
    with pytest.raises(InvalidParameterError, match="scenario"):
        ce.parallel_env(3)  # type: ignore[arg-type]
    env = ce.parallel_env()
    with pytest.raises(InvalidParameterError, match="seed"):
        env.reset(seed=-1)
    with pytest.raises(InvalidParameterError, match="max_cycles"):
        env.max_cycles = 0


def test_scenario_instance_and_override() -> None:
    sc = ce.make_scenario("constant", n_agents=4)
    env = ce.parallel_env(sc, u_max=3.0)
    assert env.scenario.n_agents == 4 and env.u_max == 3.0 and env.scenario.graph == sc.graph


def test_seeding_reproduces_and_differs() -> None:
    def run(seed: int) -> list[np.ndarray]:
        env = ce.parallel_env("constant", n_agents=6)
        obs, _ = env.reset(seed=seed)
        out = [np.stack(list(obs.values()))]
        for _ in range(3):
            obs, *_ = env.step({a: [0.3] for a in env.agents})
            out.append(np.stack(list(obs.values())))
        return out

    a, b, c = run(11), run(11), run(12)
    assert all(np.array_equal(p, q) for p, q in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_substeps_auto_is_the_default_and_reported_in_infos() -> None:
    """dt = 0.2 with time-varying coefficients works (one RK4 step would be refused: its reference
    model is unstable at h * lambda_max = 0.2 * 20), with the substeps it picked in every info."""
    kw: dict[str, Any] = {"graph": "complete", "n_agents": 20, "dt": 0.2, "max_cycles": 5}
    with pytest.raises(InvalidParameterError, match="substeps >= 2"):
        ce.parallel_env("time-varying", substeps=1, **kw)
    env = ce.parallel_env("time-varying", **kw)
    _, infos = env.reset(seed=0)
    s = env.core.substeps
    assert s > 1 and infos["agent_0"]["substeps"] == s
    _, _, _, _, infos = env.step({a: np.zeros(1, np.float32) for a in env.agents})
    assert all(info["substeps"] == s for info in infos.values())
    assert ce.parallel_env("time-varying", substeps=3, **kw).core.substeps == 3
    with pytest.raises(InvalidParameterError, match="substeps: must be 'auto' or an int >= 1"):
        ce.parallel_env("time-varying", substeps="many", **kw)
