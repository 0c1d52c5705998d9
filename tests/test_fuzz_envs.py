"""Property-based fuzzing of every environment view over random scenario configurations.

Configurations (:func:`configs`): graph families and custom graphs (edge lists, networkx graphs,
adjacency matrices) with ``n`` from 2 to 200 (large ``n`` rare, for speed), coefficient ranges
including negative (unstable) ``alpha``, antagonistic and asymmetric ``beta`` (fixed vectors too),
every variation with random amplitude and frequency, reference weights ``xi``, ``dt``, ``u_max``,
``divergence_bound``, and every environment option. Action sequences (:func:`action_plans`) mix
uniform actions with the extremes of the box, zeros, bang-bang, out-of-box values (clipped) and
tiny values.

Properties:

* the PettingZoo (parallel and AEC) and Gymnasium API invariants hold;
* no NaN or inf ever leaves an env (observations, state, rewards, infos);
* a diverging run ends through the divergence guard: ``terminated`` with ``diverged=True``, the
  core state bounded by ``2 * divergence_bound``;
* single env, vector env, PettingZoo env and the SB3 adapter agree bit for bit for the same seeds;
* the fast paths agree with the plain path (numba vs numpy backend where available, dense vs
  sparse kernel, the core's unguarded common-case step vs its guarded step, the parallel env's
  batched action conversion vs per-agent conversion) and with independent computations;
* actions of every dtype numpy offers, in every view and on both backends: the real ones step as
  their float64 values, bit for bit; the others raise ``InvalidActionError`` and nothing advances;
* the TorchRL env under actions of every real dtype torch offers (float16, bfloat16, float8, the
  integers) equals the PettingZoo envs under the same values in float64, row by row, across its
  partial resets; bool and complex actions are refused.

Every env step is counted (``FUZZ_STATS``); the totals are printed at the end of the session.
``HYPOTHESIS_PROFILE=long python -m pytest tests/test_fuzz_envs.py`` (see ``tests/fuzz.py``)
runs long episodes and reaches 10^6 fuzzed env steps.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import inspect
import math
import os
import warnings
from typing import Any

import gymnasium
import networkx as nx
import numpy as np
import pytest
import scipy.linalg
from conftest import FUZZ_STATS, NUMPY_DTYPES, in_dtype, refused_array, torch_dtypes, torch_in_dtype
from conftest import sb3_adapter as SharedPolicyVecEnv
from hypothesis import assume, given
from hypothesis import strategies as st

from consensus_env import env as aec_env
from consensus_env import parallel_env
from consensus_env.backends import numba as numba_backend
from consensus_env.core import ConsensusCore
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import EpisodeEndedError, InvalidParameterError
from consensus_env.graphs import GRAPH_FAMILIES
from consensus_env.scenarios import Scenario, make_scenario

#: Episode-length multiplier: the long profile runs long episodes (10^6 steps in all).
SCALE = int(os.environ.get("FUZZ_SCALE", "6" if os.environ.get("HYPOTHESIS_PROFILE") == "long" else "1"))
#: Real-axis stability limit of classical RK4: its amplification 1 + z + z^2/2 + z^3/6 + z^4/24
#: (positive for real z) is <= 1 on [-RK4_LIMIT, 0]; the boundary solves 1 + z/2 + z^2/6 + z^3/24 = 0.
RK4_LIMIT = -float(next(r.real for r in np.roots([1 / 24, 1 / 6, 1 / 2, 1]) if abs(r.imag) < 1e-9))


def count(kind: str, steps: int = 1) -> None:
    """Add ``steps`` env steps of ``kind`` (parallel, aec, gym, views, diverging, core) to the totals."""
    FUZZ_STATS["env_steps"] = FUZZ_STATS.get("env_steps", 0) + steps
    FUZZ_STATS[kind] = FUZZ_STATS.get(kind, 0) + steps


# ============================================================================ strategies
def random_connected_edges(rng: np.random.Generator, n: int, extra: int) -> list[tuple[int, int]]:
    """A random spanning tree plus ``extra`` random chords (duplicates and both orientations
    kept: the graph builder must deduplicate them)."""
    perm = rng.permutation(n)
    edges = [(int(perm[i]), int(perm[rng.integers(0, i)])) for i in range(1, n)]
    for _ in range(extra):
        i, j = (int(v) for v in rng.integers(0, n, 2))
        if i != j:
            edges.append((i, j) if rng.random() < 0.5 else (j, i))
    return edges


@st.composite
def sizes(draw: st.DrawFn) -> int:
    """``n`` in 2..200; most draws small, a few medium, rarely large."""
    bucket = draw(st.integers(0, 39))
    if bucket < 30:
        return draw(st.integers(2, 8))
    if bucket < 38:
        return draw(st.integers(9, 40))
    return draw(st.integers(41, 200))


def log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda e: float(10.0**e))


@st.composite
def scenarios(draw: st.DrawFn) -> Scenario:
    """A random :class:`Scenario` built through the public ``make_scenario`` path."""
    kind = draw(st.sampled_from(["paper", "family", "family", "family", "edges", "networkx", "adjacency"]))
    if kind == "paper":
        name = draw(st.sampled_from(["paper-a", "paper-b", "paper-c", "paper-d"]))
        ov: dict[str, Any] = {}
        if draw(st.booleans()):  # randomise what the paper fixes
            ov.update(alpha=None, beta=None, x0=None)
    else:
        name = draw(st.sampled_from(["constant", "time-varying", "antagonistic"]))
        n = draw(sizes())
        gseed = draw(st.integers(0, 2**16))
        if kind == "family":
            fams = [f for f in GRAPH_FAMILIES if n >= 3 or f not in ("ring", "small-world")]
            fam = draw(st.sampled_from(fams))
            params: dict[str, Any] = {}
            if fam == "erdos-renyi" and draw(st.booleans()):
                params["p"] = draw(st.floats(min(1.0, 2.5 * math.log(n) / n), 1.0))
            if fam == "small-world" and draw(st.booleans()):
                params["k"] = draw(st.integers(2, n - 1))
                params["p"] = draw(st.floats(0.0, 1.0))
            if fam == "scale-free" and draw(st.booleans()):
                params["m"] = draw(st.integers(1, n - 1))
            ov = {"graph": fam, "n_agents": n, "graph_seed": gseed, "graph_params": params}
        else:
            rng = np.random.default_rng(gseed)
            edges = random_connected_edges(rng, n, draw(st.integers(0, 2 * n)))
            spec: Any = edges
            if kind == "networkx":
                spec = nx.Graph()
                spec.add_nodes_from(range(n))
                spec.add_edges_from(edges)
            elif kind == "adjacency":
                spec = np.zeros((n, n), dtype=draw(st.sampled_from([np.int64, np.float64, bool])))
                for i, j in edges:
                    spec[i, j] = spec[j, i] = 1
            ov = {"graph": spec, "n_agents": n}
        lo = draw(st.floats(-2.0, 3.0))
        ov["alpha_range"] = (lo, lo + draw(st.floats(0.0, 3.0)))
        lo = draw(st.floats(-2.0, 2.0))
        ov["beta_range"] = (lo, lo + draw(st.floats(0.0, 3.0)))
        ov["antagonistic_fraction"] = draw(st.sampled_from([0.0, 0.0, 0.3, 1.0]) | st.floats(0.0, 1.0))
        ov["variation"] = draw(st.sampled_from(["constant", "sinusoidal", "smooth-random"]))
        ov["amplitude"] = draw(st.sampled_from([0.0, 0.2, 1.0]) | st.floats(0.0, 1.5))
        ov["frequency"] = draw(log_uniform(0.01, 20.0))
        lo = draw(st.floats(-5.0, 5.0))
        ov["x0_range"] = (lo, lo + draw(st.floats(0.0, 10.0)))
    ov["u_max"] = draw(log_uniform(1e-3, 1e3))
    # the guard's bound: at least max |x0| (an episode must start inside it; test_errors checks
    # that make_scenario rejects anything else)
    if "x0_range" in ov:
        reach = max(abs(v) for v in ov["x0_range"])
    elif name.startswith("paper-") and "x0" not in ov:
        reach = 1.2  # the paper's x0 = (0.2, 0.4, 1.2)
    else:
        reach = 1.0  # the default x0_range (0, 1)
    ov["divergence_bound"] = max(reach, draw(st.sampled_from([1.0, 10.0, 1e3, 1e6, 1e12, 1e20])))
    sc = make_scenario(name, **ov)
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    extra: dict[str, Any] = {}
    if draw(st.integers(0, 3)) == 0:  # positive reference weights (Remark 2)
        extra["xi"] = tuple(rng.uniform(0.05, 5.0, sc.graph.m).tolist())
    if draw(st.integers(0, 4)) == 0:  # fixed, asymmetric, possibly antagonistic coefficients
        g = sc.graph
        extra["alpha"] = tuple((g.degrees * rng.uniform(-1.0, 2.0, g.n)).tolist())
        extra["beta"] = tuple(rng.uniform(-1.5, 1.5, g.num_directed_edges).tolist())
    return sc.replace(**extra) if extra else sc


HAVE_CONDITIONS = "link_model" in Scenario.__dataclass_fields__


def link_model(sc: Scenario) -> str:
    return str(getattr(sc, "link_model", "none"))


@st.composite
def network_conditions(draw: st.DrawFn, sc: Scenario, dt: float) -> Scenario:
    """``sc`` with a random link model (bernoulli, markov, schedule) and/or channel imperfections."""
    ov: dict[str, Any] = {}
    model = draw(st.sampled_from(["none", "bernoulli", "markov", "schedule"]))
    ov["link_model"] = model
    if model == "bernoulli":
        ov["link_drop_prob"] = draw(st.sampled_from([0.0, 1.0]) | st.floats(0.0, 1.0))
    elif model == "markov":
        ov["link_mean_up"] = dt * draw(st.floats(1.0, 100.0))
        ov["link_mean_down"] = dt * draw(st.floats(1.0, 100.0))
    elif model == "schedule":
        edges = [tuple(e) for e in sc.graph.edges.tolist()]
        rng = np.random.default_rng(draw(st.integers(0, 2**16)))
        ov["link_schedule"] = [
            [e for e in edges if rng.random() < 0.5] for _ in range(draw(st.integers(1, 3)))
        ]
        ov["link_schedule_period"] = dt * draw(st.floats(0.5, 20.0))
    if draw(st.booleans()):
        ov["obs_noise_std"] = draw(st.floats(0.0, 1.0))
    if draw(st.booleans()):
        ov["own_noise_std"] = draw(st.floats(0.0, 1.0))
    if draw(st.booleans()):
        ov["delay_steps"] = draw(st.integers(0, 4))
    if draw(st.booleans()):
        ov["quantisation_step"] = draw(st.sampled_from([0.0, 1e-3, 0.1, 1.0]))
    return sc.replace(**ov)


@st.composite
def configs(draw: st.DrawFn) -> dict[str, Any]:
    """Keyword arguments of every env view: ``scenario`` (a Scenario), ``dt``, ``max_cycles`` and
    the env options."""
    sc = draw(scenarios())
    kw: dict[str, Any] = {
        "scenario": sc,
        "dt": draw(log_uniform(1e-3, 0.3)),
        "max_cycles": draw(st.integers(1, 40 * SCALE)),
    }
    for opt in ("prev_action", "time_feature", "graph_obs"):
        if draw(st.booleans()):
            kw[opt] = True
    if draw(st.booleans()):
        kw["reward"] = draw(st.sampled_from(["local", "shared"]))
    if draw(st.booleans()):
        kw["control_cost"] = draw(st.floats(0.0, 1.0))
    if draw(st.booleans()):
        kw["obs_dtype"] = draw(st.sampled_from([np.float32, np.float64, "float32"]))
    if HAVE_CONDITIONS and draw(st.integers(0, 3)) == 0:  # link failures, imperfect information
        sc = draw(network_conditions(sc, kw["dt"]))
        kw["scenario"] = sc
    methods = ["auto", "rk4"] + ([] if sc.time_varying or link_model(sc) != "none" else ["exact"])
    kw["method"] = draw(st.sampled_from(methods))
    if kw["method"] != "exact" and draw(st.booleans()):
        kw["substeps"] = draw(st.integers(1, 4))
    return kw


MODES = ("uniform", "uniform", "uniform", "one", "minus_one", "zero", "bang", "over", "tiny", "edge")


@st.composite
def action_plans(draw: st.DrawFn) -> tuple[int, list[str]]:
    """A seed and one mode per step; :func:`plan_actions` turns them into ``(steps, B, n)``."""
    steps = draw(st.integers(1, 60 * SCALE))
    if SCALE == 1:
        modes = draw(st.lists(st.sampled_from(MODES), min_size=1, max_size=8))
    else:
        modes = [draw(st.sampled_from(MODES)) for _ in range(8)]
    return draw(st.integers(0, 2**31 - 1)), [modes[k % len(modes)] for k in range(steps)]


def plan_actions(plan: tuple[int, list[str]], b: int, n: int) -> np.ndarray:
    """``(steps, b, n)`` float32 actions from a plan (extremes of the box included)."""
    seed, modes = plan
    rng = np.random.default_rng(seed)
    out = np.empty((len(modes), b, n), dtype=np.float32)
    for k, mode in enumerate(modes):
        if mode == "uniform":
            a = rng.uniform(-1.0, 1.0, (b, n))
        elif mode in ("one", "minus_one", "zero"):
            a = np.full((b, n), {"one": 1.0, "minus_one": -1.0, "zero": 0.0}[mode])
        elif mode == "bang":
            a = rng.choice([-1.0, 1.0], (b, n))
        elif mode == "over":  # outside the box: the env clips to [-1, 1]
            a = rng.uniform(-1e3, 1e3, (b, n))
        elif mode == "tiny":
            a = rng.choice([1e-38, -1e-38, 1e-45, 0.0], (b, n))
        else:  # the float32 neighbours of the box edges
            a = rng.choice(
                [
                    np.nextafter(np.float32(1), np.float32(2)),
                    np.float32(1),
                    np.nextafter(np.float32(1), np.float32(0)),
                    np.float32(-1),
                    np.nextafter(np.float32(-1), np.float32(-2)),
                ],
                (b, n),
            )
        out[k] = a
    return out


# ============================================================================ helpers
def reference_lambda_max(sc: Scenario) -> float:
    """Largest eigenvalue of the weighted reference Laplacian, built with networkx."""
    g = nx.Graph()
    g.add_nodes_from(range(sc.n_agents))
    w = sc.xi_array()
    for k, (i, j) in enumerate(sc.graph.edges.tolist()):
        g.add_edge(i, j, weight=float(w[k]))
    lap = nx.laplacian_matrix(g, nodelist=range(sc.n_agents), weight="weight").toarray()
    return float(np.linalg.eigvalsh(lap.astype(np.float64))[-1])


def uses_rk4(kw: dict[str, Any]) -> bool:
    sc: Scenario = kw["scenario"]
    method = kw.get("method", "auto")
    if method == "auto":
        return sc.time_varying or sc.n_agents > 64 or link_model(sc) != "none"
    return bool(method == "rk4")


def rk4_reference_unstable(kw: dict[str, Any]) -> bool:
    """True when RK4 cannot integrate the (known) reference model at this step with the explicit
    ``substeps``: some mode of ``-L_xi`` has ``h * lambda > RK4_LIMIT`` (with a margin for round-off
    at the boundary). Never with ``substeps="auto"`` (the default), which picks enough."""
    if not uses_rk4(kw) or kw.get("substeps", "auto") == "auto":
        return False
    h = kw["dt"] / kw.get("substeps", 1)
    return h * reference_lambda_max(kw["scenario"]) > RK4_LIMIT * (1 - 1e-9)


def build_or_reject(factory: Any, kw: dict[str, Any]) -> Any:
    """Build a view; a configuration whose reference model RK4 cannot integrate must be
    rejected with an InvalidParameterError naming ``dt``/``substeps`` (checked independently)."""
    if rk4_reference_unstable(kw):
        with pytest.raises(InvalidParameterError, match="substeps"):
            factory(**kw)
        assume(False)
    substeps = kw.get("substeps", "auto")
    if substeps != "auto" and uses_rk4(kw) and (
            kw["dt"] / substeps * reference_lambda_max(kw["scenario"]) > RK4_LIMIT * (1 - 1e-6)):
        assume(False)  # too close to the boundary to tell either way
    env = factory(**kw)
    core = env.unwrapped.core if hasattr(env, "unwrapped") else env.core
    if uses_rk4(kw):  # the substeps in use (the explicit ones, or "auto"'s) integrate the reference model
        assert kw["dt"] / core.substeps * reference_lambda_max(kw["scenario"]) <= RK4_LIMIT * (1 + 1e-9)
    return env


def assert_finite(value: Any, what: str) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            assert_finite(v, f"{what}[{k!r}]")
    elif isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            assert_finite(v, f"{what}[{k}]")
    elif isinstance(value, (bool, np.bool_, str)) or value is None:
        pass
    else:
        arr = np.asarray(value)
        if arr.dtype.kind in "fc":
            assert np.all(np.isfinite(arr)), f"{what} is not finite: {value!r}"


def assert_core_guarded(core: ConsensusCore) -> None:
    """The core's documented bound: finite, ``|x| <= 2 divergence_bound``, live rows within it."""
    assert np.all(np.isfinite(core.x)) and np.all(np.isfinite(core.r)) and np.all(np.isfinite(core.t))
    assert np.all(np.abs(core.x) <= 2 * core.divergence_bound)
    live = ~core.diverged
    assert np.all(np.abs(core.x[live]) <= core.divergence_bound)


def space_contains(space: gymnasium.spaces.Box, x: np.ndarray) -> bool:
    return bool(x.dtype == space.dtype and x.shape == space.shape and space.contains(x))


# ============================================================================ properties
@given(configs(), action_plans(), st.integers(0, 2**31 - 1))
def test_parallel_env_api_and_no_nonfinite(
    kw: dict[str, Any], plan: tuple[int, list[str]], seed: int
) -> None:
    """PettingZoo ParallelEnv invariants on every step, across episode ends and resets."""
    env = build_or_reject(parallel_env, kw)
    n = env.scenario.n_agents
    agents = [f"agent_{i}" for i in range(n)]
    assert env.possible_agents == agents
    spaces = {a: (env.observation_space(a), env.action_space(a)) for a in agents}
    obs, infos = env.reset(seed=seed)
    actions = plan_actions(plan, 1, n)[:, 0]
    ended = 0
    for k in range(len(actions)):
        assert env.agents == agents
        assert set(obs) == set(agents) and set(infos) == set(agents)
        for a in agents:
            assert env.observation_space(a) is spaces[a][0] and env.action_space(a) is spaces[a][1]
            assert space_contains(spaces[a][0], obs[a]), (a, obs[a])
        state = env.state()
        assert space_contains(env.state_space, state)
        assert_finite(infos, "infos")
        obs, rew, term, trunc, infos = env.step({a: actions[k, i : i + 1] for i, a in enumerate(agents)})
        count("parallel")
        assert set(rew) == set(term) == set(trunc) == set(infos) == set(obs) == set(agents)
        assert_finite(obs, "obs")
        assert_finite(rew, "rewards")
        assert_finite(infos, "infos")
        assert all(isinstance(v, float) for v in rew.values())
        assert all(isinstance(v, bool) for v in (*term.values(), *trunc.values()))
        te, tr = term["agent_0"], trunc["agent_0"]
        assert all(v == te for v in term.values()) and all(v == tr for v in trunc.values())
        diverged = infos["agent_0"]["diverged"]
        assert te == diverged == bool(env.core.diverged[0])  # termination <=> the guard tripped
        assert_core_guarded(env.core)
        for a in agents:
            assert space_contains(spaces[a][0], obs[a]), (a, obs[a])
        if te or tr:
            assert env.agents == []
            if ended == 0:
                with pytest.raises(EpisodeEndedError, match="reset"):
                    env.step({})
            ended += 1
            obs, infos = env.reset()
        else:
            assert tr == (env._engine.steps[0] >= env.max_cycles)
            assert env.agents == agents
    env.close()


@given(configs(), action_plans(), st.integers(0, 2**31 - 1))
def test_aec_env_api(kw: dict[str, Any], plan: tuple[int, list[str]], seed: int) -> None:
    """The AEC form: agent_iter / last / step(None) for done agents, observations in their spaces."""
    kw = {**kw, "max_cycles": min(kw["max_cycles"], 15)}
    build_or_reject(parallel_env, kw)
    env = aec_env(**kw)
    n = kw["scenario"].n_agents
    env.reset(seed=seed)
    actions = plan_actions(plan, 1, n)[:, 0]
    steps = 0
    for agent in env.agent_iter(max_iter=n * len(actions) + n):
        obs, rew, te, tr, info = env.last()
        assert space_contains(env.observation_space(agent), obs)
        assert_finite(rew, "reward")
        assert_finite(info, "info")
        assert te == info["diverged"]
        i = int(agent.split("_")[1])
        env.step(None if (te or tr) else actions[min(steps // n, len(actions) - 1), i : i + 1])
        steps += 1
    count("aec", steps // max(n, 1))
    assert env.agents == [] or steps == n * len(actions) + n
    env.close()


@given(configs(), action_plans(), st.integers(0, 2**31 - 1))
def test_gymnasium_env_api(kw: dict[str, Any], plan: tuple[int, list[str]], seed: int) -> None:
    """Gymnasium Env invariants: reset/step types, observations in the space, EpisodeEndedError."""
    env = build_or_reject(ConsensusGymEnv, kw)
    n = env.scenario.n_agents
    obs, info = env.reset(seed=seed)
    assert space_contains(env.observation_space, obs) and isinstance(info, dict)
    for a in plan_actions(plan, 1, n)[:, 0]:
        obs, reward, terminated, truncated, info = env.step(a)
        count("gym")
        assert space_contains(env.observation_space, obs), obs
        assert isinstance(reward, float) and math.isfinite(reward)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
        assert_finite(info, "info")
        assert terminated == info["diverged"]
        assert_core_guarded(env.core)
        if terminated or truncated:
            with pytest.raises(EpisodeEndedError):
                env.step(a)
            obs, info = env.reset()
            assert space_contains(env.observation_space, obs)
    env.close()


@given(configs(), action_plans(), st.integers(0, 2**20), st.integers(1, 3))
def test_views_agree_bit_for_bit(kw: dict[str, Any], plan: tuple[int, list[str]], seed: int, b: int) -> None:
    """Same seeds, same actions: Gymnasium env == vector env row, PettingZoo env == SB3 rows, and
    the Gymnasium env == the PettingZoo env over their first episode; bit for bit."""
    build_or_reject(ConsensusGymEnv, kw)
    gyms = [ConsensusGymEnv(**kw) for _ in range(b)]
    pars = [parallel_env(**kw) for _ in range(b)]
    vec = ConsensusVectorEnv(b, **kw)
    sb3 = SharedPolicyVecEnv(b, **kw)
    n = vec.scenario.n_agents
    agents = pars[0].possible_agents
    g_obs = [g.reset(seed=seed + i)[0] for i, g in enumerate(gyms)]
    p_obs = [p.reset(seed=seed + i)[0] for i, p in enumerate(pars)]
    v_obs, _ = vec.reset(seed=seed)
    assert sb3.seed(seed) == [seed + i for i in range(b)]
    s_obs = sb3.reset()
    g_done, first = [False] * b, [True] * b  # first: both timelines still in their first episode
    acts = plan_actions(plan, b, n)
    for k in range(len(acts)):
        a = acts[k]
        for i in range(b):
            assert np.array_equal(v_obs[i], g_obs[i])
            p_stack = np.stack([p_obs[i][ag] for ag in agents])
            assert np.array_equal(s_obs[i * n : (i + 1) * n], p_stack)
            if first[i]:
                assert np.array_equal(g_obs[i].reshape(n, -1), p_stack)
        v_obs, v_rew, v_te, v_tr, v_info = vec.step(a)
        s_obs, s_rew, s_done, s_info = sb3.step(a.reshape(b * n, 1))
        count("views", 4 * b)
        assert s_rew.dtype == np.float32 and s_done.dtype == bool
        for i in range(b):
            if g_done[i]:  # the vector env's next-step autoreset
                g_obs[i], info = gyms[i].reset()
                rew, te, tr = 0.0, False, False
            else:
                g_obs[i], rew, te, tr, info = gyms[i].step(a[i])
            assert v_rew[i] == rew and v_te[i] == te and v_tr[i] == tr
            for key, value in info.items():
                assert v_info[key][i] == value, key
            g_done[i] = te or tr
            po, pr, pte, ptr, pinfo = pars[i].step({ag: a[i, j : j + 1] for j, ag in enumerate(agents)})
            p_rew = np.array([pr[ag] for ag in agents])
            assert np.array_equal(s_rew[i * n : (i + 1) * n], p_rew.astype(np.float32))
            p_end = pte["agent_0"] or ptr["agent_0"]
            if first[i]:  # Gymnasium == PettingZoo: the mean reward, the same flags and infos
                assert rew == float(p_rew.mean()) and te == pte["agent_0"] and tr == ptr["agent_0"]
                assert info == pinfo["agent_0"]
            assert s_done[i * n : (i + 1) * n].tolist() == [p_end] * n
            if p_end:
                for j, ag in enumerate(agents):
                    info_row = s_info[i * n + j]
                    assert np.array_equal(info_row["terminal_observation"], po[ag])
                    assert info_row["TimeLimit.truncated"] == (ptr[ag] and not pte[ag])
                    assert info_row["diverged"] == pinfo[ag]["diverged"]
                po, _ = pars[i].reset()  # the SB3 adapter resets in the same step
                first[i] = False
            p_obs[i] = po
        for arr in (v_obs, v_rew, s_obs, s_rew):
            assert_finite(arr, "output")
    for e in (*gyms, *pars, vec, sb3):
        e.close()


# ---------------------------------------------------------------------------- divergence
@st.composite
def unstable_problems(draw: st.DrawFn) -> tuple[dict[str, Any], float]:
    """A plant that must diverge: ``alpha <= -a < 0``, ``beta >= 0``, ``x0 >= 0``, ``u = +u_max``,
    so ``x_i(t) >= (u_max / a) (e^{a t} - 1)`` (comparison with ``dx/dt >= a x + u_max``).
    Returns the env kwargs and the time by which every run must have crossed the bound."""
    n = draw(st.integers(2, 12))
    fam = draw(st.sampled_from(["line", "star", "complete"] + (["ring"] if n >= 3 else [])))
    hi = -draw(st.floats(0.1, 2.0))  # alpha_i = d_i U(lo, hi), d_i >= 1
    lo = hi - draw(st.floats(0.0, 2.0))
    amplitude = draw(st.floats(0.0, 0.9))  # alpha(t) = abar (1 + A sin) keeps its sign
    a = abs(hi) * (1.0 - amplitude)
    u_max = draw(log_uniform(1e-2, 1e2))
    x0_hi = draw(st.floats(0.0, 2.0))
    bound = max(x0_hi, draw(st.sampled_from([1.0, 10.0, 1e3, 1e6])))
    dt = draw(st.floats(1e-3, 0.4)) / max(a, 1e-9) * 0.5  # h a <= 0.2: RK4 tracks e^{a t} closely
    dt = min(dt, 0.2)
    t_cross = math.log1p(bound * a / u_max) / a
    max_cycles = 2 * math.ceil(t_cross / dt) + 5
    assume(max_cycles <= 3000)
    sc = make_scenario(
        draw(st.sampled_from(["constant", "time-varying"])),
        graph=fam,
        n_agents=n,
        alpha_range=(lo, hi),
        beta_range=(0.0, draw(st.floats(0.0, 2.0))),
        amplitude=amplitude,
        x0_range=(0.0, x0_hi),
        u_max=u_max,
        divergence_bound=bound,
    )
    return {"scenario": sc, "dt": dt, "max_cycles": max_cycles}, t_cross


@given(unstable_problems(), st.integers(0, 2**20), st.sampled_from(["parallel", "gym", "vector", "sb3"]))
def test_diverging_run_ends_through_the_guard(
    problem: tuple[dict[str, Any], float], seed: int, view: str
) -> None:
    kw, t_cross = problem
    n = kw["scenario"].n_agents
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no floating-point warning may escape either
        if view == "parallel":
            env = parallel_env(**kw)
            env.reset(seed=seed)
            steps = 0
            while env.agents:
                obs, rew, te, tr, info = env.step({a: np.ones(1, np.float32) for a in env.agents})
                steps += 1
                assert_finite((obs, rew, info, env.state()), "parallel")
            ended_by, diverged = (te["agent_0"], tr["agent_0"]), info["agent_0"]["diverged"]
        elif view == "gym":
            env = ConsensusGymEnv(**kw)
            env.reset(seed=seed)
            steps, te_, tr_ = 0, False, False
            while not (te_ or tr_):
                obs, rew, te_, tr_, info = env.step(np.ones(n, np.float32))
                steps += 1
                assert_finite((obs, rew, info), "gym")
            ended_by, diverged = (te_, tr_), info["diverged"]
        elif view == "vector":
            env = ConsensusVectorEnv(2, **kw)
            env.reset(seed=seed)
            steps, te_v = 0, np.zeros(2, bool)
            seen = np.zeros(2, bool)
            while not seen.all() and steps < kw["max_cycles"]:
                obs, rew, te_v, tr_v, info = env.step(np.ones((2, n), np.float32))
                steps += 1
                assert_finite((obs, rew, info), "vector")
                assert np.array_equal(te_v & ~seen, info["diverged"] & ~seen)
                seen |= te_v | tr_v
            ended_by, diverged = (bool(seen.all()), False), True
        else:
            env = SharedPolicyVecEnv(1, **kw)
            env.seed(seed)
            env.reset()
            steps = 0
            while True:
                obs, rew, done, infos = env.step(np.ones((n, 1), np.float32))
                steps += 1
                assert_finite((obs, rew), "sb3")
                if done.all():
                    break
            ended_by = (not infos[0]["TimeLimit.truncated"], False)
            diverged = bool(infos[0]["diverged"])
            assert_finite(infos[0]["terminal_observation"], "terminal_observation")
        count("diverging", steps)
        assert_core_guarded(env.core)
        env.close()
    assert ended_by == (True, False) and diverged  # terminated (not truncated), flagged
    assert steps * kw["dt"] <= 2 * t_cross + 5 * kw["dt"]


@given(
    scenarios(),
    st.integers(0, 2**20),
    log_uniform(1e-3, 0.3),
    st.sampled_from(["auto", "rk4"]),
    st.integers(1, 3),
)
def test_one_diverging_row_does_not_perturb_the_others(
    sc: Scenario, seed: int, dt: float, method: str, substeps: int
) -> None:
    """The core's common-case step (nothing to guard) and its guarded step give the other rows
    the same bits: a batch with a frozen, diverged row vs the same rows alone."""
    kw = {"scenario": sc, "dt": dt, "method": method, "substeps": substeps}
    if rk4_reference_unstable(kw):
        assume(False)
    rng = np.random.default_rng(seed)
    draws = [sc.sample(rng) for _ in range(3)]
    # row 1: an instance that must leave the bound in its first step (alpha = -1/dt, no coupling,
    # no time variation, x0 at 0.999 bound, u >= 0: x grows by at least e^1 per step), so the
    # core itself flags it and every step of with_bad takes the guarded path, while alone (if
    # nothing else diverges) takes the common-case fast path
    c = draws[1][1]
    bad = dataclasses.replace(
        c,
        alpha_bar=np.full(sc.n_agents, -1.0 / dt),
        beta_bar=np.zeros_like(c.beta_bar),
        weight=np.zeros_like(c.weight),
    )
    draws[1] = (np.full(sc.n_agents, 0.999 * sc.divergence_bound), bad)
    with_bad = core_for(sc, 3, dt, method=method, substeps=substeps)
    alone = core_for(sc, 2, dt, method=method, substeps=substeps)
    with_bad.reset_rows(np.arange(3), np.stack([d[0] for d in draws]), [d[1] for d in draws])
    alone.reset_rows(np.arange(2), np.stack([draws[0][0], draws[2][0]]), [draws[0][1], draws[2][1]])
    u = np.zeros((3, sc.n_agents))
    u[1] = sc.u_max
    assert with_bad.step(u)[1] and with_bad.diverged[1]
    alone.step(u[[0, 2]])
    assert np.array_equal(with_bad.x[[0, 2]], alone.x) and np.array_equal(with_bad.r[[0, 2]], alone.r)
    frozen = with_bad.x[1].copy()
    urng = np.random.default_rng(seed + 1)
    for _ in range(8):
        u = urng.uniform(-1, 1, (3, sc.n_agents)) * sc.u_max
        new3 = with_bad.step(u)
        new2 = alone.step(u[[0, 2]])
        count("core", 5)
        assert np.array_equal(with_bad.x[[0, 2]], alone.x) and np.array_equal(with_bad.r[[0, 2]], alone.r)
        assert np.array_equal(with_bad.t[[0, 2]], alone.t)
        assert np.array_equal(new3[[0, 2]], new2) and not new3[1]  # flagged once, then frozen
        assert np.array_equal(with_bad.x[1], frozen) and with_bad.t[1] == dt
        assert_core_guarded(alone)


# ---------------------------------------------------------------------------- fast paths
def core_args(sc: Scenario, b: int, dt: float) -> dict[str, Any]:
    """The keyword arguments of a core (numpy/numba or torch) for ``b`` rows of ``sc``."""
    return {"batch_size": b, "dt": dt, "xi": sc.xi_array(), "variation": sc.variation,
            "amplitude": sc.amplitude if sc.time_varying else 0.0, "divergence_bound": sc.divergence_bound}


def core_for(sc: Scenario, b: int, dt: float, **kw: Any) -> ConsensusCore:
    return ConsensusCore(sc.graph, **core_args(sc, b, dt), **kw)


def independent_step(
    sc: Scenario,
    draws: list[Any],
    x: np.ndarray,
    r: np.ndarray,
    t: np.ndarray,
    u: np.ndarray,
    dt: float,
    method: str,
    substeps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """One step per row, written from the paper's equations with dense networkx matrices:
    ZOH by ``scipy.linalg.expm`` of the augmented matrix, or textbook RK4 on ``dx = A(t) x + u``."""
    g = sc.graph.to_networkx()
    edges = np.array(
        sorted([(i, j) for i, j in g.edges] + [(j, i) for i, j in g.edges]), dtype=np.int64
    ).reshape(-1, 2)  # the documented directed-edge order
    xi = sc.xi_array()
    lap = np.zeros((sc.n_agents,) * 2)
    for k, (i, j) in enumerate(sc.graph.edges.tolist()):
        lap[i, j] = lap[j, i] = -xi[k]
    lap -= np.diag(lap.sum(axis=1))
    amp = sc.amplitude if sc.time_varying else 0.0
    xs, rs = [], []
    for row, c in enumerate(draws):

        def plant(tt: float, c: Any = c) -> np.ndarray:
            if amp:
                sa = (c.weight * np.sin(c.omega * tt + c.phase_alpha)).sum(axis=1)
                sb = (c.weight * np.sin(c.omega * tt + c.phase_beta)).sum(axis=1)
                al, be = c.alpha_bar * (1 + amp * sa), c.beta_bar * (1 + amp * sb)
            else:
                al, be = c.alpha_bar, c.beta_bar
            a = -np.diag(al)
            a[edges[:, 0], edges[:, 1]] = be  # a simple graph: no duplicate (i, j)
            return a

        xr, rr, uu = x[row], r[row], u[row]
        if method == "exact":
            n = sc.n_agents
            aug = np.zeros((n + 1, n + 1))
            aug[:n, :n], aug[:n, n] = plant(0.0), uu
            xs.append((scipy.linalg.expm(aug * dt) @ np.append(xr, 1.0))[:n])
            rs.append(scipy.linalg.expm(-lap * dt) @ rr)
            continue
        h, tt = dt / substeps, float(t[row])

        def f(s: float, v: np.ndarray, plant: Any = plant, uu: np.ndarray = uu) -> np.ndarray:
            return np.asarray(plant(s) @ v + uu)

        for _ in range(substeps):
            k1 = f(tt, xr)
            k2 = f(tt + h / 2, xr + h / 2 * k1)
            k3 = f(tt + h / 2, xr + h / 2 * k2)
            k4 = f(tt + h, xr + h * k3)
            xr = xr + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            q1 = -lap @ rr
            q2 = -lap @ (rr + h / 2 * q1)
            q3 = -lap @ (rr + h / 2 * q2)
            q4 = -lap @ (rr + h * q3)
            rr = rr + h / 6 * (q1 + 2 * q2 + 2 * q3 + q4)
            tt += h
        xs.append(xr)
        rs.append(rr)
    return np.array(xs), np.array(rs)


BACKEND = "backend" in inspect.signature(ConsensusCore.__init__).parameters


@given(
    scenarios(),
    st.integers(0, 2**20),
    st.integers(1, 3),
    log_uniform(1e-3, 0.1),
    st.sampled_from(["exact", "rk4"]),
    st.integers(1, 3),
)
def test_fast_paths_agree_with_the_plain_path(
    sc: Scenario, seed: int, b: int, dt: float, method: str, substeps: int
) -> None:
    """Every kernel / backend of the core against an independent dense per-row computation, and
    against each other; ``dt`` scaled so that the steps are well resolved."""
    assume(sc.n_agents <= 60)
    if method == "exact":
        assume(not sc.time_varying)
        substeps = 1
    rng = np.random.default_rng(seed)
    draws = [sc.sample(rng) for _ in range(b)]
    x0 = np.stack([d[0] for d in draws])
    samples = [d[1] for d in draws]
    scale = max(
        float(np.max(np.abs(c.alpha_bar)))
        + float(np.max(np.abs(c.beta_bar), initial=0.0)) * sc.graph.max_degree
        for c in samples
    ) * (1 + (sc.amplitude if sc.time_varying else 0))
    dt = dt / max(1.0, scale, reference_lambda_max(sc))
    variants: list[dict[str, Any]] = [{"kernel": "dense"}, {"kernel": "sparse"}] if method == "rk4" else [{}]
    if BACKEND:
        variants = [{**v, "backend": be} for v in variants for be in ("numpy", "auto")]
    cores: list[Any] = [core_for(sc, b, dt, method=method, substeps=substeps, **v) for v in variants]
    torch_core = _torch_core()
    if torch_core is not None:  # the torch backend, on the CPU
        cores.append(torch_core(sc.graph, **core_args(sc, b, dt), method=method, substeps=substeps,
                                device="cpu"))
    for core in cores:
        core.reset_rows(np.arange(b), x0, samples)
    x, r, t = x0.copy(), x0.copy(), np.zeros(b)
    urng = np.random.default_rng(seed + 1)
    for _ in range(5):
        u = urng.uniform(-1, 1, (b, sc.n_agents)) * min(sc.u_max, 10.0)
        for core in cores:
            core.step(u)
        count("core", b * len(cores))
        x, r = independent_step(sc, samples, x, r, t, u, dt, method, substeps)
        t = t + dt
        if np.any(np.abs(x) > sc.divergence_bound):
            break
        xs = max(1.0, float(np.max(np.abs(x))))
        for core in cores:
            np.testing.assert_allclose(as_numpy(core.x), x, rtol=0, atol=1e-9 * xs)
            np.testing.assert_allclose(
                as_numpy(core.r), r, rtol=0, atol=1e-9 * max(1.0, float(np.max(np.abs(r))))
            )
            assert np.array_equal(as_numpy(core.t), cores[0].t)
        for core in cores[1:]:  # the variants agree with each other to round-off
            np.testing.assert_allclose(as_numpy(core.x), cores[0].x, rtol=0, atol=1e-12 * xs)


def as_numpy(v: Any) -> np.ndarray:
    """A numpy array from a numpy array or a (CPU) torch tensor."""
    return np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v)


def _torch_core() -> Any:
    """A :class:`ConsensusCore` on the torch backend (``None`` without torch, an optional package)."""
    if importlib.util.find_spec("torch") is None:
        return None
    return functools.partial(ConsensusCore, backend="torch")


@given(configs(), action_plans(), st.integers(0, 2**20))
def test_action_formats_agree(kw: dict[str, Any], plan: tuple[int, list[str]], seed: int) -> None:
    """The parallel env's batched action conversion (float32 arrays ``(1,)``) and its per-agent
    fallback (Python floats, 0-d arrays, lists, float64 arrays mixed) give the same bits."""
    kw = {**kw, "max_cycles": min(kw["max_cycles"], 12)}
    fast = build_or_reject(parallel_env, kw)
    slow = parallel_env(**kw)
    fast.reset(seed=seed)
    slow.reset(seed=seed)
    n = fast.scenario.n_agents
    agents = fast.possible_agents
    kinds = [
        float,
        lambda v: np.float64(v),
        lambda v: [v],
        lambda v: np.array(v, np.float64),
        lambda v: np.array([v], np.float32),
    ]
    for a in plan_actions(plan, 1, n)[:12, 0]:
        fo = fast.step({ag: a[i : i + 1] for i, ag in enumerate(agents)})
        so = slow.step({ag: kinds[i % len(kinds)](float(a[i])) for i, ag in enumerate(agents)})
        count("parallel", 2)
        for f_part, s_part in zip(fo, so, strict=True):
            for ag in agents:
                assert (
                    np.array_equal(np.asarray(f_part[ag]), np.asarray(s_part[ag]))
                    if not isinstance(f_part[ag], dict)
                    else f_part[ag] == s_part[ag]
                )
        if not fast.agents:
            break


# ---------------------------------------------------------------------------- copy and pickle
COPY_VIEWS = ("parallel", "aec", "gym", "vector", "sb3", "engine")


def build_view(view: str, kw: dict[str, Any], b: int) -> Any:
    from consensus_env.envs.batched import BatchedConsensusEnv

    if view == "parallel":
        return parallel_env(**kw)
    if view == "aec":
        return aec_env(**kw)
    if view == "gym":
        return ConsensusGymEnv(**kw)
    if view == "vector":
        return ConsensusVectorEnv(b, **kw)
    if view == "sb3":
        return SharedPolicyVecEnv(b, **kw)
    rest = {k: v for k, v in kw.items() if k != "scenario"}
    return BatchedConsensusEnv(kw["scenario"], batch_size=b, **rest)


def engine_of(view: str, env: Any) -> Any:
    return env if view == "engine" else (env.unwrapped if view == "aec" else env)._engine


def reset_view(view: str, env: Any, seed: int | None) -> Any:
    if view in ("parallel", "gym", "vector"):
        return env.reset(seed=seed)
    if view == "aec":
        env.reset(seed=seed)
        return env.last()
    if view == "sb3":
        if seed is not None:
            env.seed(seed)
        return env.reset()
    b = env.batch_size
    env.seed_rows(range(b), [None if seed is None else seed + i for i in range(b)])
    env.reset_rows(np.arange(b))
    return env.observe()


def step_view(view: str, env: Any, a: np.ndarray) -> Any:
    """One step of any view under actions ``a (B, n)``, resetting a single env whose episode ended
    (the vector env and the SB3 adapter reset themselves); returns everything it returned."""
    n = a.shape[1]
    if view == "parallel":
        out = env.step({ag: a[0, i : i + 1] for i, ag in enumerate(env.agents)})
        return (out, env.reset()) if not env.agents else out
    if view == "aec":
        seen = []
        for agent in env.agent_iter(max_iter=n):
            obs, rew, te, tr, info = env.last()
            seen.append((agent, obs, rew, te, tr, info))
            i = int(agent.split("_")[1])
            env.step(None if (te or tr) else a[0, i : i + 1])
        if not env.agents:
            env.reset()
            seen.append(env.last())
        return seen
    if view == "gym":
        out = env.step(a[0])
        return (out, env.reset()) if out[2] or out[3] else out
    if view == "vector":
        return env.step(a)
    if view == "sb3":
        return env.step(a.reshape(-1, 1))
    out = env.step_observe(a.astype(np.float64))  # (the shells' float64 actions: the same compiled step)
    env.reset_rows(np.flatnonzero(out[4]))
    return out, env.observe()


def assert_same(x: Any, y: Any, where: str = "output") -> None:
    """``x`` and ``y`` equal bit for bit, recursively (dicts, sequences, arrays, scalars)."""
    if isinstance(x, dict):
        assert isinstance(y, dict) and list(x) == list(y), where
        for k in x:
            assert_same(x[k], y[k], f"{where}[{k!r}]")
    elif isinstance(x, (list, tuple)):
        assert isinstance(y, type(x)) and len(x) == len(y), where
        for i, (u, v) in enumerate(zip(x, y, strict=True)):
            assert_same(u, v, f"{where}[{i}]")
    elif isinstance(x, (str, bool, type(None))) or hasattr(x, "keys"):
        assert x == y, where
    else:
        u, v = np.asarray(x), np.asarray(y)
        assert u.dtype == v.dtype and u.shape == v.shape and np.array_equal(u, v), where


def engine_state(eng: Any) -> tuple[np.ndarray, ...]:
    core = eng.core
    return (core.x.copy(), core.r.copy(), core.t.copy(), core.diverged.copy(), eng.steps.copy(),
            eng.prev_action, eng.observe())


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@given(configs(), action_plans(), st.integers(0, 2**20), st.sampled_from(COPY_VIEWS),
       st.sampled_from(["deepcopy", "pickle"]), st.integers(0, 60), st.integers(1, 3))
def test_copies_continue_bit_for_bit(backend: str, kw: dict[str, Any], plan: tuple[int, list[str]], seed: int,
                                     view: str, how: str, cut: int, b: int) -> None:
    """A deep copy or an unpickled copy of any view, taken at a random point of a random episode
    (autoresets included), continues bit for bit as the original under the same actions, and
    stepping it leaves the original untouched; with the compiled backend and with numpy."""
    import copy
    import pickle

    kw = {**kw, "max_cycles": min(kw["max_cycles"], 15)}
    b = b if view in ("vector", "sb3", "engine") else 1
    assume(b * kw["scenario"].n_agents ** 2 < 30_000)  # serial kernels (copying does not depend on threads)
    with pytest.MonkeyPatch.context() as mp:
        if backend == "numpy":
            mp.setattr(numba_backend, "AVAILABLE", False)
        build_or_reject(parallel_env, kw)
        env = build_view(view, kw, b)
    reset_view(view, env, seed)
    n = engine_of(view, env).n
    acts = plan_actions(plan, b, n)
    cut = min(cut, len(acts))
    for a in acts[:cut]:
        step_view(view, env, a)
    twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
    rest = acts[cut:] if len(acts) > cut else acts[:1]
    before = engine_state(engine_of(view, env))
    twin_out = [step_view(view, twin, a) for a in rest]
    assert_same(engine_state(engine_of(view, env)), before, "the original's state")
    for a, out in zip(rest, twin_out, strict=True):
        assert_same(step_view(view, env, a), out)
    assert_same(engine_state(engine_of(view, twin)), engine_state(engine_of(view, env)), "state")
    count("copies", 2 * len(rest) * b)


# ---------------------------------------------------------------------------- action dtypes
DTYPE_VIEWS = ("parallel", "aec", "gym", "vector", "sb3")


@pytest.mark.parametrize("backend", ["auto", "numpy"])
@given(configs(), action_plans(), st.integers(0, 2**20), st.sampled_from(DTYPE_VIEWS),
       st.sampled_from(NUMPY_DTYPES), st.integers(0, 10), st.integers(1, 3))
def test_every_action_dtype_steps_like_float64(backend: str, kw: dict[str, Any], plan: tuple[int, list[str]],
                                               seed: int, view: str, dtype: np.dtype[Any], cut: int,
                                               b: int) -> None:
    """Actions of every dtype numpy offers, in every view, with the compiled backend and with
    numpy: a real dtype (int8 .. uint64, float16 .. longdouble) takes the step its values take as
    float64, bit for bit, through episode ends and autoresets; any other dtype (bool, complex,
    str, bytes, object, datetime, timedelta, void) raises InvalidActionError at any point of an
    episode, and the env has not advanced."""
    from consensus_env.errors import InvalidActionError

    kw = {**kw, "max_cycles": min(kw["max_cycles"], 15)}
    b = b if view in ("vector", "sb3") else 1
    with pytest.MonkeyPatch.context() as mp:
        if backend == "numpy":
            mp.setattr(numba_backend, "AVAILABLE", False)
        build_or_reject(parallel_env, kw)
        env, ref = build_view(view, kw, b), build_view(view, kw, b)
    assert_same(reset_view(view, env, seed), reset_view(view, ref, seed))
    n = engine_of(view, env).n
    acts = plan_actions(plan, b, n)
    if dtype.kind not in "iuf":
        for a in acts[: min(cut, len(acts))]:
            step_view(view, env, a)
        core = engine_of(view, env).core
        t = core.t.copy()
        with pytest.raises(InvalidActionError, match="must be real numbers") as info:
            step_view(view, env, refused_array(dtype, acts.shape[1:]))
        assert "\n" not in str(info.value) and np.array_equal(core.t, t)
        count("dtypes", b * (min(cut, len(acts)) + 1))
        return
    for a in acts:
        typed = in_dtype(a, dtype)
        assert_same(step_view(view, env, typed), step_view(view, ref, typed.astype(np.float64)))
    count("dtypes", 2 * b * len(acts))


TORCH_REAL, TORCH_REFUSED = torch_dtypes()
HAVE_TORCHRL = bool(TORCH_REAL) and importlib.util.find_spec("torchrl") is not None


@pytest.mark.skipif(not HAVE_TORCHRL, reason="needs torch and torchrl (the torchrl extra)")
@given(configs(), action_plans(), st.integers(0, 2**20), st.integers(1, 3), st.data())
def test_torchrl_env_actions(kw: dict[str, Any], plan: tuple[int, list[str]], seed: int, b: int,
                             data: st.DataObject) -> None:
    """The TorchRL env under random actions in every real dtype torch offers (float16, bfloat16,
    float8, int8 .. uint64, float32, float64): row ``i`` equals the PettingZoo env seeded
    ``seed + i`` under the float64 values of the same actions, bit for bit, across TorchRL's partial
    resets; its outputs are finite and inside their specs. A bool or complex action, at a random
    step, raises InvalidActionError and nothing advances."""
    import torch
    from tensordict import TensorDict

    from consensus_env.errors import InvalidActionError
    from consensus_env.wrappers.torchrl import ConsensusTorchEnv

    kw = {**kw, "max_cycles": min(kw["max_cycles"], 15)}
    build_or_reject(parallel_env, kw)
    env = ConsensusTorchEnv(num_envs=b, **kw)
    pars = [parallel_env(**kw) for _ in range(b)]
    agents = pars[0].possible_agents
    n = len(agents)
    dtype = data.draw(st.sampled_from(TORCH_REAL), label="dtype")
    acts = plan_actions(plan, b, n)[: 30 * SCALE]
    bad_at = data.draw(st.integers(0, len(acts) - 1), label="refused action at step")
    bad_dtype = data.draw(st.sampled_from(TORCH_REFUSED), label="refused dtype")
    env.set_seed(seed)
    td = env.reset()
    p_obs = [np.stack(list(p.reset(seed=seed + i)[0].values())) for i, p in enumerate(pars)]
    obs_spec = env.full_observation_spec[("agents", "observation")]
    for k, a in enumerate(acts):
        for i in range(b):
            assert np.array_equal(td["agents", "observation"][i].numpy(), p_obs[i])
        if k == bad_at:
            t = env.engine.core.t.copy()
            bad = TensorDict({"agents": TensorDict({"action": torch.zeros((b, n, 1), dtype=bad_dtype)},
                                                   batch_size=[b, n])}, batch_size=[b])
            with pytest.raises(InvalidActionError, match="must be real numbers"):
                env.step(bad)
            assert np.array_equal(env.engine.core.t, t)
        typed = torch_in_dtype(a[..., None], dtype)
        values = typed.to(torch.float64).numpy()[..., 0]
        td["agents", "action"] = typed
        out, td = env.step_and_maybe_reset(td)
        count("torchrl", b)
        nxt = out["next"]
        obs = nxt["agents", "observation"]
        assert obs_spec.is_in(obs) and torch.isfinite(obs).all() and torch.isfinite(nxt["state"]).all()
        rew = nxt["agents", "reward"].numpy()[..., 0]
        assert np.isfinite(rew).all()
        for i, p in enumerate(pars):
            po, pr, pte, ptr, _ = p.step({ag: values[i, j : j + 1] for j, ag in enumerate(agents)})
            assert np.array_equal(obs[i].numpy(), np.stack(list(po.values())))
            assert np.array_equal(rew[i], np.array([pr[ag] for ag in agents], dtype=np.float32))
            assert bool(nxt["terminated"][i, 0]) == pte["agent_0"]
            assert bool(nxt["truncated"][i, 0]) == ptr["agent_0"]
            p_obs[i] = np.stack(list(p.reset()[0].values())) if pte["agent_0"] or ptr["agent_0"] else \
                np.stack(list(po.values()))
