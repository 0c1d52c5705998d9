"""Every malformed input is a clear, typed error naming the parameter and what is allowed.

One case per test (``pytest -v`` lists them): malformed graphs, ``n < 2``, bad ``dt``, a horizon
that is not a whole multiple of ``dt``, non-finite / wrong-shape / wrong-dtype actions, actions
for finished or unknown agents, steps after the episode ended (or before any reset), unknown
keyword arguments of every public constructor and function, unknown scenario / policy names,
malformed ``--set`` and CLI flags, and corrupted or incompatible ``sb3:PATH`` model files.

Each case checks the exception type (from :mod:`consensus_env.errors`, or Python's own
``TypeError`` for a fixed signature) and the words its message must contain: the parameter's
name and what is allowed. Where an action is rejected, the env must not have advanced.
"""

from __future__ import annotations

import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import networkx as nx
import numpy as np
import pytest
from conftest import sb3_adapter as SharedPolicyVecEnv

import consensus_env as ce
from consensus_env.core import ConsensusCore
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.envs.consensus_v0 import raw_env
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import (
    ConsensusEnvError,
    EpisodeEndedError,
    GraphError,
    InvalidActionError,
    InvalidParameterError,
    MemoryLimitError,
    UnknownParameterError,
)
from consensus_env.graphs import Graph, make_graph
from consensus_env.observations import LocalObservation
from consensus_env.registration import ENV_ID
from consensus_env.scenarios import make_scenario
from consensus_env.simulate import num_steps, simulate, simulate_batch


def raises(exc: type[BaseException], fn: Callable[[], Any], *words: str) -> str:
    """Call ``fn``, expect ``exc``; every word must appear in the message. Returns the message."""
    with pytest.raises(exc) as info:
        fn()
    msg = str(info.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


def test_every_error_class_is_also_the_builtin_a_caller_expects() -> None:
    assert issubclass(InvalidParameterError, ValueError) and issubclass(GraphError, InvalidParameterError)
    assert issubclass(UnknownParameterError, TypeError) and issubclass(InvalidActionError, ValueError)
    assert issubclass(EpisodeEndedError, RuntimeError)
    assert issubclass(MemoryLimitError, InvalidParameterError) and issubclass(MemoryLimitError, MemoryError)
    assert ce.MemoryLimitError is MemoryLimitError
    for cls in (
        InvalidParameterError,
        GraphError,
        UnknownParameterError,
        InvalidActionError,
        EpisodeEndedError,
        MemoryLimitError,
    ):
        assert issubclass(cls, ConsensusEnvError)


# ============================================================================ graphs
ADJ_DISCONNECTED = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]])
ADJ_SELF_LOOP = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])
ADJ_ASYMMETRIC = np.array([[0, 1, 0], [0, 0, 1], [0, 1, 0]])
ADJ_NEGATIVE = np.array([[0, -2, 0], [-2, 0, 1], [0, 1, 0]])
DIGRAPH = nx.DiGraph([(0, 1), (1, 2)])
STR_NODES = nx.Graph([("a", "b"), ("b", "c")])

GRAPH_CASES: dict[str, tuple[Callable[[], Any], tuple[str, ...]]] = {
    "disconnected edge list": (lambda: make_graph([(0, 1), (2, 3)]), ("graph:", "disconnected", "connected")),
    "disconnected adjacency": (lambda: make_graph(ADJ_DISCONNECTED), ("graph:", "disconnected", "[2, 3]")),
    "isolated node (n given)": (lambda: make_graph([(0, 1), (1, 2)], 4), ("graph:", "disconnected", "[3]")),
    "disconnected networkx": (lambda: make_graph(nx.Graph([(0, 1), (2, 3)])), ("graph:", "disconnected")),
    "self-loop edge list": (
        lambda: make_graph([(0, 1), (1, 1)]),
        ("graph:", "self-loop at node 1", "not allowed"),
    ),
    "self-loop adjacency": (lambda: make_graph(ADJ_SELF_LOOP), ("graph:", "self-loop at node 1", "diagonal")),
    "asymmetric adjacency": (lambda: make_graph(ADJ_ASYMMETRIC), ("graph:", "asymmetric", "undirected")),
    "non-square adjacency": (lambda: make_graph(np.zeros((3, 4))), ("graph:", "square", "(3, 4)")),
    "negative adjacency entry": (lambda: make_graph(ADJ_NEGATIVE), ("graph:", "weights >= 0", "-2")),
    "3-d array": (lambda: make_graph(np.zeros((2, 2, 2))), ("graph:", "edge list", "adjacency")),
    "n < 2 (family)": (lambda: make_graph("line", 1), ("graph:", "at least 2", "n_agents=1")),
    "n < 2 (Graph)": (lambda: Graph(1, np.zeros((0, 2), dtype=np.int64)), ("graph:", "at least 2", "n=1")),
    "n < 2 (edge list)": (lambda: make_graph([], 1), ("graph:", "at least 2")),
    "ring with n = 2": (lambda: make_graph("ring", 2), ("n_agents:", "at least 3")),
    "label out of range": (lambda: make_graph([(0, 5)], 3), ("graph:", "0..2", "5")),
    "non-integer labels": (lambda: make_graph([(0, 1.5), (1.5, 2)]), ("graph:", "integers")),
    "string node labels": (lambda: make_graph(STR_NODES), ("graph:", "node labels", "0..2")),
    "directed networkx graph": (lambda: make_graph(DIGRAPH), ("graph:", "DiGraph", "undirected")),
    "unknown family": (lambda: make_graph("hexagon", 5), ("graph:", "unknown family", "ring")),
    "bad family parameter": (lambda: make_graph("erdos-renyi", 5, p=2.0), ("p:", "(0, 1]")),
    "never connected": (lambda: make_graph("erdos-renyi", 30, p=0.01), ("graph:", "no connected graph")),
    "through make_scenario": (
        lambda: make_scenario("constant", graph=[(0, 1), (2, 3)], n_agents=4),
        ("graph:", "disconnected"),
    ),
    "through parallel_env": (
        lambda: ce.parallel_env("constant", graph=ADJ_ASYMMETRIC, n_agents=3),
        ("graph:", "asymmetric"),
    ),
    "n < 2 through parallel_env": (
        lambda: ce.parallel_env("constant", n_agents=1),
        ("n_agents=1", "at least 2"),
    ),
}


@pytest.mark.parametrize("case", list(GRAPH_CASES))
def test_malformed_graph(case: str) -> None:
    fn, words = GRAPH_CASES[case]
    exc = (
        InvalidParameterError
        if case in ("ring with n = 2", "bad family parameter", "unknown family")
        else GraphError
    )
    raises(exc, fn, *words)


# ============================================================================ dt, horizon
BAD_DT = [0.0, -0.01, float("nan"), float("inf"), "0.1", True]
DT_BUILDERS: dict[str, Callable[[Any], Any]] = {
    "parallel_env": lambda dt: ce.parallel_env("paper-a", dt=dt),
    "aec env": lambda dt: ce.env("paper-a", dt=dt),
    "gym env": lambda dt: ConsensusGymEnv("paper-a", dt=dt),
    "vector env": lambda dt: ConsensusVectorEnv(2, "paper-a", dt=dt),
    "sb3 adapter": lambda dt: SharedPolicyVecEnv(2, "paper-a", dt=dt),
    "core": lambda dt: ConsensusCore(make_graph("line", 3), batch_size=1, dt=dt),
    "simulate": lambda dt: simulate("paper-a", horizon=1.0, dt=dt),
    "num_steps": lambda dt: num_steps(1.0, dt),
}


@pytest.mark.parametrize("where", list(DT_BUILDERS))
@pytest.mark.parametrize("dt", BAD_DT, ids=repr)
def test_bad_dt(where: str, dt: Any) -> None:
    raises(InvalidParameterError, lambda: DT_BUILDERS[where](dt), "dt:", "> 0")


def test_horizon_not_a_multiple_of_dt_suggests_the_nearest_multiple() -> None:
    """What happens: InvalidParameterError naming ``horizon``, suggesting the nearest whole
    multiple of ``dt`` (at least one step). A round-off distance (1e-9 relative) is accepted."""
    raises(
        InvalidParameterError,
        lambda: num_steps(1.004, 0.01),
        "horizon:",
        "whole multiple of dt=0.01",
        "Use horizon=1.",
    )
    raises(InvalidParameterError, lambda: num_steps(1.006, 0.01), "Use horizon=1.01")
    raises(InvalidParameterError, lambda: num_steps(0.003, 0.01), "Use horizon=0.01")  # not 0
    raises(
        InvalidParameterError, lambda: simulate("paper-a", horizon=2.05, dt=0.1), "horizon:", "Use horizon=2"
    )
    raises(
        InvalidParameterError, lambda: simulate_batch("paper-a", horizon=0.25, dt=0.1, seeds=[0]), "horizon:"
    )
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        raises(InvalidParameterError, lambda bad=bad: num_steps(bad, 0.01), "horizon:", "> 0")
    assert num_steps(0.1 * 3, 0.1) == 3  # 0.30000000000000004: round-off, not an error
    assert num_steps(20.0, 0.01) == 2000


def test_rk4_step_too_long_for_the_reference_model() -> None:
    """A reference model RK4 cannot integrate (h * lambda_max(L_xi) > 2.785) would grow to NaN:
    an explicit number of substeps that short is rejected at construction, with the number of
    substeps that works (``substeps="auto"``, the default, picks enough)."""
    msg = raises(
        InvalidParameterError,
        lambda: ce.parallel_env("time-varying", n_agents=10, xi=[100.0] * 10, substeps=1),
        "dt, substeps:",
        "substeps >= 2",
        "reference model",
    )
    assert "h * lambda_max(L_xi) = 4 " in msg  # ring: lambda_max(L) = 4 * xi = 400, h = 0.01
    ce.parallel_env("time-varying", n_agents=10, xi=[100.0] * 10, substeps=2)  # the suggestion works
    raises(
        InvalidParameterError,
        lambda: ce.parallel_env("constant", graph="complete", n_agents=100, dt=0.05, substeps=1),
        "substeps >= 2",
    )


def test_initial_states_beyond_the_divergence_bound() -> None:
    raises(
        InvalidParameterError,
        lambda: make_scenario("paper-a", divergence_bound=1.0),
        "x0:",
        "divergence_bound=1",
        "max |x0| <= divergence_bound",
    )
    raises(
        InvalidParameterError,
        lambda: make_scenario("constant", x0_range=(-5.0, 1.0), divergence_bound=2.0),
        "x0_range:",
        "|x0| = 5",
    )
    make_scenario("constant", x0_range=(-5.0, 1.0), divergence_bound=5.0)  # on the bound: allowed


# ============================================================================ scenario / env values
VALUE_CASES: dict[str, tuple[Callable[[], Any], tuple[str, ...]]] = {
    "u_max = 0": (lambda: make_scenario("paper-a", u_max=0.0), ("u_max:", "> 0")),
    "divergence_bound < 0": (
        lambda: make_scenario("paper-a", divergence_bound=-1.0),
        ("divergence_bound:", "> 0"),
    ),
    "alpha_range low > high": (
        lambda: make_scenario("constant", alpha_range=(2.0, 1.0)),
        ("alpha_range:", "low <= high"),
    ),
    "beta_range not a pair": (lambda: make_scenario("constant", beta_range=1.0), ("beta_range:", "pair")),
    "alpha wrong length": (
        lambda: make_scenario("paper-a", alpha=(1.0, 2.0)),
        ("alpha:", "3 finite numbers"),
    ),
    "beta with NaN": (lambda: make_scenario("paper-a", beta=(1.0, np.nan, 1.0, 1.0)), ("beta:", "finite")),
    "xi not positive": (lambda: make_scenario("paper-a", xi=(1.0, 0.0)), ("xi:", "> 0")),
    "antagonistic_fraction > 1": (
        lambda: make_scenario("constant", antagonistic_fraction=1.5),
        ("antagonistic_fraction:", "<= 1.0"),
    ),
    "unknown variation": (
        lambda: make_scenario("constant", variation="wobbly"),
        ("variation:", "sinusoidal"),
    ),
    "negative amplitude": (lambda: make_scenario("time-varying", amplitude=-0.1), ("amplitude:", ">= 0")),
    "max_cycles = 0": (lambda: ce.parallel_env("paper-a", max_cycles=0), ("max_cycles:", ">= 1")),
    "substeps = 0": (lambda: ce.parallel_env("paper-a", substeps=0), ("substeps:", ">= 1")),
    "unknown method": (lambda: ce.parallel_env("paper-a", method="euler"), ("method:", "rk4")),
    "exact with time variation": (
        lambda: ce.parallel_env("time-varying", method="exact"),
        ("method:", "rk4"),
    ),
    "unknown reward": (lambda: ce.parallel_env("paper-a", reward="global"), ("reward:", "shared")),
    "negative control_cost": (
        lambda: ce.parallel_env("paper-a", control_cost=-1.0),
        ("control_cost:", "[0, 1e+30]"),
    ),
    "control_cost overflowing float32 rewards": (
        lambda: SharedPolicyVecEnv(1, "paper-a", control_cost=1e39),
        ("control_cost:", "[0, 1e+30]", "float32"),
    ),
    "integer obs_dtype": (lambda: ce.parallel_env("paper-a", obs_dtype=np.int32), ("obs_dtype:", "float32")),
    "integer reward_dtype": (
        lambda: BatchedConsensusEnv("paper-a", reward_dtype=np.int32),
        ("reward_dtype:", "np.float64 or np.float32"),
    ),
    "non-bool agent_rows": (
        lambda: BatchedConsensusEnv("paper-a", agent_rows="yes"),
        ("agent_rows:", "True or False"),
    ),
    "non-bool option": (
        lambda: ce.parallel_env("paper-a", prev_action="yes"),
        ("prev_action:", "True or False"),
    ),
    "unknown render_mode": (
        lambda: ce.parallel_env("paper-a", render_mode="ascii"),
        ("render_mode:", "rgb_array"),
    ),
    "num_envs = 0 (vector)": (lambda: ConsensusVectorEnv(0, "paper-a"), ("num_envs:", ">= 1")),
    "num_envs = 0 (sb3)": (lambda: SharedPolicyVecEnv(0, "paper-a"), ("num_envs:", ">= 1")),
    "negative seed": (lambda: ce.parallel_env("paper-a").reset(seed=-1), ("seed:", ">= 0")),
    "vector seed list length": (
        lambda: ConsensusVectorEnv(2, "paper-a").reset(seed=[1]),
        ("seed:", "one per"),
    ),
    "scenario of the wrong type": (lambda: ce.parallel_env(3), ("scenario:", "list_scenarios()")),
}


@pytest.mark.parametrize("case", list(VALUE_CASES))
def test_bad_value(case: str) -> None:
    fn, words = VALUE_CASES[case]
    raises(InvalidParameterError, fn, *words)


# ============================================================================ actions
N = 3  # paper-a: agent_0 .. agent_2


def parallel_view() -> Any:
    env = ce.parallel_env("paper-a", max_cycles=5)
    env.reset(seed=0)
    return env


BAD_ONE_ACTION: dict[str, tuple[Any, type[BaseException], tuple[str, ...]]] = {
    "nan": (np.array([np.nan], np.float32), InvalidActionError, ("agent_1", "finite")),
    "inf": (np.array([np.inf], np.float32), InvalidActionError, ("agent_1", "finite")),
    "-inf": (-np.inf, InvalidActionError, ("agent_1", "finite")),
    "shape (2,)": (np.zeros(2, np.float32), InvalidActionError, ("agent_1", "shape (1,)", "(2,)")),
    "shape (1, 1)": (np.zeros((1, 1), np.float32), InvalidActionError, ("agent_1", "shape (1,)")),
    "empty": (np.zeros(0, np.float32), InvalidActionError, ("agent_1", "shape (1,)")),
    "complex": (np.array([0.5 + 1j]), InvalidActionError, ("agent_1", "real numbers", "complex")),
    "string": ("0.5", InvalidActionError, ("agent_1", "real numbers")),
    "bool": (True, InvalidActionError, ("agent_1", "real numbers", "bool")),
    "None": (None, InvalidActionError, ("agent_1", "real numbers")),
    "object": (object(), InvalidActionError, ("agent_1", "real numbers")),
    "ragged": ([0.1, [0.2]], InvalidActionError, ("agent_1", "real numbers")),
}


@pytest.mark.parametrize("case", list(BAD_ONE_ACTION))
def test_bad_action_parallel(case: str) -> None:
    value, exc, words = BAD_ONE_ACTION[case]
    env = parallel_view()
    good = {a: np.zeros(1, np.float32) for a in env.agents}
    raises(exc, lambda: env.step({**good, "agent_1": value}), *words)
    assert env.core.t[0] == 0.0 and env.agents == env.possible_agents  # nothing advanced
    env.step(good)  # and the env still works
    assert env.core.t[0] == pytest.approx(0.01)


@pytest.mark.parametrize("case", ["nan", "inf", "shape (2,)", "complex", "string", "None"])
def test_bad_action_aec(case: str) -> None:
    value, exc, words = BAD_ONE_ACTION[case]
    env = ce.env("paper-a", max_cycles=5)
    env.reset(seed=0)
    with pytest.raises(exc) as info:
        for agent in env.agent_iter(max_iter=N):
            env.step(value if agent == "agent_1" else np.zeros(1, np.float32))
    for w in words:
        assert w in str(info.value)
    assert env.unwrapped.core.t[0] == 0.0


GYM_BAD: dict[str, tuple[Any, tuple[str, ...]]] = {
    "nan": (np.array([0.0, np.nan, 0.0], np.float32), ("agent_1", "finite")),
    "inf": (np.array([0.0, 0.0, np.inf], np.float32), ("agent_2", "finite")),
    "shape (2,)": (np.zeros(2, np.float32), ("action:", "shape (3,)", "agent_0..agent_2")),
    "shape (3, 1)": (np.zeros((3, 1), np.float32), ("action:", "shape (3,)")),
    "complex": (np.zeros(3) + 1j, ("action:", "real numbers")),
    "strings": (np.array(["0", "0", "0"]), ("action:", "real numbers")),
    "bools": (np.zeros(3, bool), ("action:", "real numbers")),
    "None": (None, ("action:", "real numbers")),
}


@pytest.mark.parametrize("case", list(GYM_BAD))
def test_bad_action_gym(case: str) -> None:
    value, words = GYM_BAD[case]
    env = ConsensusGymEnv("paper-a")
    env.reset(seed=0)
    raises(InvalidActionError, lambda: env.step(value), *words)
    assert env.core.t[0] == 0.0
    env.step(np.zeros(3, np.float32))


VEC_BAD: dict[str, tuple[Any, tuple[str, ...]]] = {
    "nan": (np.array([[0, 0, 0], [0, 0, np.nan]], np.float32), ("environment 1", "agent_2", "finite")),
    "shape": (np.zeros((3, 3), np.float32), ("actions:", "(num_envs, n_agents) = (2, 3)")),
    "complex": (np.zeros((2, 3)) + 1j, ("actions:", "real numbers")),
}


@pytest.mark.parametrize("case", list(VEC_BAD))
def test_bad_action_vector(case: str) -> None:
    value, words = VEC_BAD[case]
    env = ConsensusVectorEnv(2, "paper-a")
    env.reset(seed=0)
    raises(InvalidActionError, lambda: env.step(value), *words)
    assert env.core.t.tolist() == [0.0, 0.0]


SB3_BAD: dict[str, tuple[Any, tuple[str, ...]]] = {
    "nan": (
        np.array([[0], [0], [0], [0], [np.nan], [0]], np.float32),
        ("environment 1", "agent_1", "finite"),
    ),
    "shape": (np.zeros((6, 2), np.float32), ("actions:", "(num_envs * n_agents, 1) = (6, 1)")),
    "strings": (np.full((6, 1), "x"), ("actions:", "real numbers")),
}


@pytest.mark.parametrize("case", list(SB3_BAD))
def test_bad_action_sb3(case: str) -> None:
    value, words = SB3_BAD[case]
    venv = SharedPolicyVecEnv(2, "paper-a")
    venv.reset()
    raises(InvalidActionError, lambda: venv.step(value), *words)  # (NaN: found by the step_wait)
    assert venv.core.t.tolist() == [0.0, 0.0]


def test_action_dict_not_a_mapping() -> None:
    env = parallel_view()
    raises(InvalidActionError, lambda: env.step([0.0, 0.0, 0.0]), "actions:", "dict agent -> action")


def test_action_for_an_unknown_agent() -> None:
    env = parallel_view()
    acts = {a: np.zeros(1, np.float32) for a in env.agents}
    raises(
        InvalidActionError,
        lambda: env.step({**acts, "agent_7": np.zeros(1)}),
        "'agent_7'",
        "not a live agent",
        "live agents:",
    )
    raises(InvalidActionError, lambda: env.step({"agent_0": 0.0, "agent_1": 0.0, "bob": 0.0}), "'bob'")
    assert env.core.t[0] == 0.0


def test_missing_action_for_a_live_agent() -> None:
    env = parallel_view()
    raises(
        InvalidActionError,
        lambda: env.step({"agent_0": 0.0, "agent_1": 0.0}),
        "agent_2",
        "every live agent must act",
    )


def test_action_for_a_finished_agent_parallel() -> None:
    """All agents end together; after the end any action dict is a step after the episode."""
    env = ce.parallel_env("paper-a", max_cycles=1)
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 0.0))
    assert env.agents == []
    raises(EpisodeEndedError, lambda: env.step({"agent_0": 0.0}), "episode has ended", "reset()")


def test_action_for_a_finished_agent_aec() -> None:
    env = ce.env("paper-a", max_cycles=1)
    env.reset(seed=0)
    for _ in range(N):
        env.step(np.zeros(1, np.float32))
    assert env.terminations or env.truncations
    raises(InvalidActionError, lambda: env.step(np.zeros(1, np.float32)), "agent_0", "done", "None")
    for agent in list(env.agents):  # the documented way out: None for every done agent
        assert env.agent_selection == agent
        env.step(None)
    assert env.agents == []


def test_aec_without_order_enforcing_raises_too() -> None:
    env = raw_env("paper-a", max_cycles=1)
    env.reset(seed=0)
    for _ in range(N):
        env.step(np.zeros(1, np.float32))
    raises(InvalidActionError, lambda: env.step(np.zeros(1, np.float32)), "done")


STEP_AFTER_END: dict[str, Callable[[], Any]] = {}


def _parallel_after_end() -> None:
    env = ce.parallel_env("paper-a", max_cycles=2)
    env.reset(seed=0)
    for _ in range(2):
        env.step(dict.fromkeys(env.possible_agents, 0.0))
    env.step(dict.fromkeys(env.possible_agents, 0.0))


def _parallel_after_divergence() -> None:
    env = ce.parallel_env("paper-d", divergence_bound=2.0, max_cycles=10_000)
    env.reset(seed=0)
    while env.agents:
        _, _, term, _, infos = env.step(dict.fromkeys(env.agents, 1.0))
    assert term["agent_0"] and infos["agent_0"]["diverged"]
    env.step(dict.fromkeys(env.possible_agents, 0.0))


def _gym_after_end() -> None:
    env = ConsensusGymEnv("paper-a", max_cycles=1)
    env.reset(seed=0)
    assert env.step(np.zeros(3, np.float32))[3]
    env.step(np.zeros(3, np.float32))


STEP_AFTER_END = {
    "parallel after truncation": _parallel_after_end,
    "parallel after divergence": _parallel_after_divergence,
    "gym after truncation": _gym_after_end,
    "parallel before reset": lambda: ce.parallel_env("paper-a").step({"agent_0": 0.0}),
    "gym before reset": lambda: ConsensusGymEnv("paper-a").step(np.zeros(3, np.float32)),
    "vector before reset": lambda: ConsensusVectorEnv(2, "paper-a").step(np.zeros((2, 3), np.float32)),
    "sb3 before reset": lambda: SharedPolicyVecEnv(2, "paper-a").step(np.zeros((6, 1), np.float32)),
    "gym.make before reset": lambda: gym.make(ENV_ID).step(np.zeros(3, np.float32)),
}


@pytest.mark.parametrize("case", list(STEP_AFTER_END))
def test_step_without_a_running_episode(case: str) -> None:
    """Parallel, Gymnasium, vector and SB3 views raise EpisodeEndedError (gym.make's own
    order-enforcing wrapper raises its ResetNeeded first). The AEC form follows PettingZoo's
    OrderEnforcingWrapper: a step after every agent is done warns and does nothing."""
    if case == "gym.make before reset":
        with pytest.raises(gym.error.ResetNeeded):
            STEP_AFTER_END[case]()
        return
    raises(EpisodeEndedError, STEP_AFTER_END[case], "reset()")


def test_vector_views_autoreset_instead() -> None:
    """The vector env and the SB3 adapter never 'end': a finished row restarts (documented)."""
    env = ConsensusVectorEnv(1, "paper-a", max_cycles=1)
    env.reset(seed=0)
    assert env.step(np.zeros((1, 3), np.float32))[3][0]
    env.step(np.zeros((1, 3), np.float32))  # the autoreset step
    assert env.core.t[0] == 0.0


# ============================================================================ unknown keywords
def _bundle_free_sb3(**kw: Any) -> Any:
    from training.sb3_policy import load_sb3_policy

    return load_sb3_policy("sb3:/nonexistent", ce.parallel_env("paper-a"), **kw)


CTX = None


def _ctx() -> Any:
    from baselines import make_context

    return make_context("paper-a")


UNKNOWN_KWARG: dict[str, Callable[..., Any]] = {
    "parallel_env": lambda **kw: ce.parallel_env("paper-a", **kw),
    "env (AEC)": lambda **kw: ce.env("paper-a", **kw),
    "raw_env": lambda **kw: raw_env("paper-a", **kw),
    "ConsensusGymEnv": lambda **kw: ConsensusGymEnv("paper-a", **kw),
    "gym.make": lambda **kw: gym.make(ENV_ID, **kw),
    "gym.make_vec": lambda **kw: gym.make_vec(
        ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", **kw
    ),
    "ConsensusVectorEnv": lambda **kw: ConsensusVectorEnv(2, **kw),
    "SharedPolicyVecEnv": lambda **kw: SharedPolicyVecEnv(2, **kw),
    "make_scenario": lambda **kw: make_scenario("paper-a", **kw),
    "make_scenario (family)": lambda **kw: make_scenario("constant", **kw),
    "Scenario.replace": lambda **kw: make_scenario("paper-a").replace(**kw),
    "make_graph (family)": lambda **kw: make_graph("ring", 5, **kw),
    "make_graph (edge list)": lambda **kw: make_graph([(0, 1)], **kw),
    "make_graph (Graph)": lambda **kw: make_graph(make_graph("ring", 4), **kw),
    "ConsensusCore": lambda **kw: ConsensusCore(make_graph("line", 3), batch_size=1, dt=0.1, **kw),
    "LocalObservation": lambda **kw: LocalObservation(make_graph("line", 3), **kw),
    "simulate": lambda **kw: simulate("paper-a", horizon=1.0, dt=0.1, **kw),
    "simulate_batch": lambda **kw: simulate_batch("paper-a", horizon=1.0, dt=0.1, seeds=[0], **kw),
    "make_context": lambda **kw: __import__("baselines").make_context("paper-a", **kw),
    "AdaptiveController": lambda **kw: __import__("baselines").AdaptiveController(_ctx(), **kw),
    "FixedGainController": lambda **kw: __import__("baselines").FixedGainController(_ctx(), **kw),
    "ZeroController": lambda **kw: __import__("baselines").ZeroController(_ctx(), **kw),
    "OracleController": lambda **kw: __import__("baselines").OracleController(_ctx(), **kw),
    "ConsensusProtocolController": lambda **kw: __import__("baselines").ConsensusProtocolController(
        _ctx(), **kw
    ),
    "load_sb3_policy": _bundle_free_sb3,
}


@pytest.mark.parametrize("where", list(UNKNOWN_KWARG))
def test_unknown_keyword_argument(where: str) -> None:
    """UnknownParameterError (a TypeError) for ``**options`` signatures, Python's TypeError for
    fixed ones; either way the message names the keyword."""
    msg = raises(TypeError, lambda: UNKNOWN_KWARG[where](bogus_option=1), "bogus_option")
    if where in (
        "parallel_env",
        "env (AEC)",
        "raw_env",
        "ConsensusGymEnv",
        "gym.make",
        "gym.make_vec",
        "ConsensusVectorEnv",
        "SharedPolicyVecEnv",
        "make_scenario",
        "make_scenario (family)",
        "Scenario.replace",
        "make_graph (family)",
        "make_graph (edge list)",
        "make_graph (Graph)",
    ):
        assert "allowed" in msg  # reject_unknown lists what is allowed


# ============================================================================ names
NAME_CASES: dict[str, tuple[Callable[[], Any], tuple[str, ...]]] = {
    "make_scenario": (lambda: make_scenario("paper-z"), ("scenario:", "'paper-z'", "paper-a", "constant")),
    "parallel_env": (lambda: ce.parallel_env("nope"), ("scenario:", "'nope'", "time-varying")),
    "gym.make": (lambda: gym.make(ENV_ID, scenario="nope"), ("scenario:", "'nope'")),
    "simulate": (lambda: simulate("nope", horizon=1.0, dt=0.1), ("scenario:", "'nope'")),
    "policy spec": (
        lambda: __import__("training.evaluation.evaluate", fromlist=["_"]).check_policy_spec("adaptiv"),
        ("policy:", "'adaptiv'", "adaptive", "sb3:ARG"),
    ),
    "policy prefix": (
        lambda: __import__("training.evaluation.evaluate", fromlist=["_"]).check_policy_spec("pt:model.pt"),
        ("policy:", "'pt:model.pt'"),
    ),
}


@pytest.mark.parametrize("case", list(NAME_CASES))
def test_unknown_name(case: str) -> None:
    fn, words = NAME_CASES[case]
    raises(InvalidParameterError, fn, *words)


# ============================================================================ CLIs
def run_eval(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from training.evaluation import evaluate

    rc = evaluate.main(["--no-progress", "--horizon", "0.1", *args])
    err = capsys.readouterr().err
    return rc, err


EVAL_CASES: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "unknown scenario": (["--scenario", "nope"], ("scenario:", "'nope'", "paper-a")),
    "unknown policy": (["--policy", "nope"], ("policy:", "'nope'", "zero")),
    "--set without =": (["--set", "u_max"], ("--set:", "KEY=VALUE", "'u_max'")),
    "--set without key": (["--set", "=3"], ("--set:", "KEY=VALUE")),
    "--set unparsable": (["--set", "u_max=[1,2"], ("--set u_max:", "Python literal")),
    "--set unknown key": (["--set", "speed=3"], ("['speed']", "allowed:", "u_max")),
    "--set bad value": (["--set", "u_max=-1"], ("u_max:", "> 0")),
    "--set disconnected graph": (
        ["--scenario", "constant", "--set", "graph=[(0,1),(2,3)]", "--set", "n_agents=4"],
        ("graph:", "disconnected"),
    ),
    "--dt 0": (["--dt", "0"], ("dt:", "> 0")),
    "--horizon off-grid": (["--horizon", "0.105"], ("horizon:", "whole multiple", "Use horizon=0.1")),
    "--seeds 0": (["--seeds", "0"], ("seeds:", ">= 1")),
    "--method": (["--method", "euler"], ("method:", "rk4")),
    "--k negative": (["--policy", "fixed-gain", "--k", "-1"], ("k",)),
    "sb3 missing path": (["--policy", "sb3:/nonexistent/model"], ("policy:", "no such file")),
    "sb3 empty path": (["--policy", "sb3:"], ("policy:", "needs a path")),
}


@pytest.mark.parametrize("case", list(EVAL_CASES))
def test_consensus_eval_bad_input(case: str, capsys: pytest.CaptureFixture[str]) -> None:
    """A one-line message naming the parameter, exit status 2, no traceback."""
    args, words = EVAL_CASES[case]
    rc, err = run_eval(["--scenario", "paper-a", "--policy", "zero", *args], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("consensus-eval: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.mark.parametrize("argv", [["--no-such-flag"], ["--seeds", "two"], ["--dt"]])
def test_consensus_eval_malformed_flags(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from training.evaluation import evaluate

    with pytest.raises(SystemExit) as info:
        evaluate.main(argv)
    assert info.value.code == 2 and "usage: consensus-eval" in capsys.readouterr().err


TRAIN_CASES: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "unknown algo": (["--algo", "dqn"], ("--algo:", "ppo")),
    "unknown scenario": (["--scenario", "nope"], ("scenario:", "'nope'")),
    "--set without =": (["--set", "u_max"], ("--set:", "KEY=VALUE")),
    "--set unknown key": (["--set", "speed=3"], ("['speed']",)),
    "--timesteps 0": (["--timesteps", "0"], ("--timesteps:", ">= 1")),
    "--dt 0": (["--dt", "0"], ("--dt:", "> 0")),
    "--net-arch": (["--net-arch", "64,x"], ("--net-arch:", "ints")),
    "--resume without a run": (["--resume", "/nonexistent/run"], ("--resume:", "args.json")),
}


@pytest.mark.parametrize("case", list(TRAIN_CASES))
def test_consensus_train_bad_input(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("stable_baselines3")
    from training import train

    args, words = TRAIN_CASES[case]
    out = tmp_path / "run"
    rc = train.main(["--out", str(out), "--timesteps", "64", "--no-progress-bar", "--no-tensorboard", *args])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("consensus-train: error: ")
    for w in words:
        assert w in line, (w, line)
    assert not (out / "checkpoints").exists()  # nothing was trained


# ============================================================================ sb3:PATH model files
@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid policy bundle of an (untrained) PPO model on paper-a's local observations."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    from training.sb3_policy import ObsLayout, save_bundle

    venv = SharedPolicyVecEnv(1, "paper-a")
    model = PPO(
        "MlpPolicy", venv, n_steps=8, batch_size=8, policy_kwargs={"net_arch": [4]}, seed=0, device="cpu"
    )
    path = tmp_path_factory.mktemp("bundle") / "good"
    save_bundle(path, model=model, algo="ppo", layout=ObsLayout(max_degree=2, n_agents=3), normalizer=None)
    return path


def _copy(bundle: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "bundle"
    shutil.copytree(bundle, dst)
    return dst


def _truncate(p: Path) -> None:
    data = (p / "model.zip").read_bytes()
    (p / "model.zip").write_bytes(data[: len(data) // 2])


def _garbage(p: Path) -> None:
    (p / "model.zip").write_bytes(b"\x00not a zip at all" * 10)


def _empty_zip(p: Path) -> None:
    with zipfile.ZipFile(p / "model.zip", "w") as z:
        z.writestr("hello.txt", "no model here")


def _bad_json(p: Path) -> None:
    (p / "policy.json").write_text('{"algo": "ppo", "layout": ', encoding="utf-8")


def _set_meta(**changes: Any) -> Callable[[Path], None]:
    def edit(p: Path) -> None:
        meta = json.loads((p / "policy.json").read_text(encoding="utf-8"))
        for key, value in changes.items():
            if key.startswith("layout."):
                meta["layout"][key[7:]] = value
            else:
                meta[key] = value
        (p / "policy.json").write_text(json.dumps(meta), encoding="utf-8")

    return edit


def _no_policy_json(p: Path) -> None:
    (p / "policy.json").unlink()


def _bad_normalizer(p: Path) -> None:
    _set_meta(normalized=True)(p)
    (p / "normalizer.npz").write_bytes(b"garbage")


def _wrong_normalizer(p: Path) -> None:
    _set_meta(normalized=True)(p)
    np.savez(p / "normalizer.npz", mean=np.zeros(5), var=np.ones(5), clip_obs=10.0, epsilon=1e-8)


MODEL_CASES: dict[str, tuple[Callable[[Path], None], tuple[str, ...], str]] = {
    "truncated model.zip": (_truncate, ("policy:", "model.zip"), "paper-a"),
    "model.zip not a zip": (_garbage, ("policy:", "not an SB3 model", "not a zip"), "paper-a"),
    "zip without a model": (_empty_zip, ("policy:", "cannot load", "corrupted"), "paper-a"),
    "corrupted policy.json": (_bad_json, ("policy:", "policy.json"), "paper-a"),
    "no policy.json": (_no_policy_json, ("policy:", "not a policy bundle"), "paper-a"),
    "other algorithm": (_set_meta(algo="sac"), ("policy:", "cannot load", "sac"), "paper-a"),
    "unknown algorithm": (_set_meta(algo="dqn"), ("algo:", "ppo"), "paper-a"),
    "layout of another size": (
        _set_meta(**{"layout.max_degree": 4}),
        ("policy:", "incompatible model", "(9,)"),
        "paper-a",
    ),
    "corrupted normaliser": (_bad_normalizer, ("policy:", "normaliser"), "paper-a"),
    "normaliser of another size": (_wrong_normalizer, ("policy:", "incompatible normaliser"), "paper-a"),
    "env of larger degree": (lambda p: None, ("policy:", "maximum degree", "<= 2"), "star-5"),
}


@pytest.mark.parametrize("case", list(MODEL_CASES))
def test_corrupted_or_incompatible_model(
    case: str, bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A damaged SB3 bundle: consensus-export (which reads it, trusted) refuses it in one line;
    consensus-eval never reads it (one line naming consensus-export). An intact one exported and
    evaluated on a graph of larger degree: one line naming both degrees."""
    from training import export
    from training.sb3_policy import load_sb3_policy

    corrupt, words, scen = MODEL_CASES[case]
    path = _copy(bundle, tmp_path)
    corrupt(path)
    if scen == "paper-a":
        raises(InvalidParameterError, lambda: export.export("sb3", path, tmp_path / "out"), *words)
        rc = export.main(["sb3", str(path), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
        assert words[0] in err
        rc, err = run_eval(["--scenario", "paper-a", "--policy", f"sb3:{path}"], capsys)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "consensus-export sb3" in err
        return
    export.export("sb3", path)  # -> path/policy
    env = ce.parallel_env("constant", graph="star", n_agents=5)
    raises(InvalidParameterError, lambda: load_sb3_policy(f"sb3:{path}", env), *words)
    # and through consensus-eval: one line, exit status 2
    extra = ["--scenario", "constant", "--set", "graph=star", "--set", "n_agents=5"]
    rc, err = run_eval([*extra, "--policy", f"sb3:{path}"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert words[0] in err


def test_the_uncorrupted_bundle_loads(bundle: Path, tmp_path: Path) -> None:
    """The control case: the same bundle, untouched, exports, loads and acts."""
    from training import export
    from training.sb3_policy import load_sb3_policy

    env = ce.parallel_env("paper-a")
    policy = load_sb3_policy(f"sb3:{export.export('sb3', bundle, tmp_path / 'p')}", env)
    obs, _ = env.reset(seed=0)
    act = policy.act(obs)
    assert set(act) == set(env.agents) and all(np.all(np.abs(a) <= 1) for a in act.values())


# ============================================================================ library probes (reliability)
# Each was a traceback (OverflowError, a bare ValueError, a TypeError), a silently wrong result or an
# out-of-memory kill; each is now a one-line typed error naming the parameter (or, where the input
# has a meaning, that meaning: see test_graphs, test_scenarios, test_channels and test_limits).
class _Unhashable:
    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return "<unhashable>"


PROBE_CASES: dict[str, tuple[Callable[[], Any], type[BaseException], tuple[str, ...]]] = {
    "make_graph seed=-1": (lambda: make_graph("erdos-renyi", 6, seed=-1), InvalidParameterError,
                           ("seed:", "None or an int >= 0", "-1")),
    "make_graph seed='x'": (lambda: make_graph("small-world", 6, seed="x"), InvalidParameterError,
                            ("seed:",)),
    "scenario graph_seed=-1": (lambda: make_scenario("constant", graph="erdos-renyi", graph_seed=-1),
                               InvalidParameterError, ("graph_seed:", ">= 0")),
    "alpha_range (-1e308, 1e308)": (lambda: ce.parallel_env("constant", alpha_range=(-1e308, 1e308)),
                                    InvalidParameterError, ("alpha_range:", "overflows float64")),
    "beta_range (-1e308, 1e308)": (lambda: make_scenario("constant", beta_range=(-1e308, 1e308)),
                                   InvalidParameterError, ("beta_range:", "overflows float64")),
    "x0_range (-1e308, 1e308)": (lambda: make_scenario("constant", x0_range=(-1e308, 1e308)),
                                 InvalidParameterError, ("x0_range:", "overflows float64")),
    "paper-d dt=10 u_max=1e308 bound=1e308": (
        lambda: ce.parallel_env("paper-d", dt=10.0, u_max=1e308, divergence_bound=1e308),
        InvalidParameterError, ("divergence_bound:", "<= 8.99e+307")),
    "alpha_range * degree * bound overflows": (
        lambda: make_scenario("constant", alpha_range=(0.0, 1e303)), InvalidParameterError,
        ("alpha_range,", "divergence_bound", "overflows float64")),
    "amplitude * coefficients overflows": (
        lambda: make_scenario("time-varying", amplitude=1e305), InvalidParameterError,
        ("amplitude", "overflows float64")),
    "xi * degree * x0 overflows": (lambda: make_scenario("paper-a", xi=(1e308, 1e308)), InvalidParameterError,
                                   ("xi, x0:", "overflows float64")),
    "frequency 1e300": (lambda: make_scenario("time-varying", frequency=1e300), InvalidParameterError,
                        ("frequency:", "<= 1e+150")),
    "markov mean times whose sum overflows": (
        lambda: make_scenario("constant", link_model="markov", link_mean_up=1e308, link_mean_down=1.7e308),
        InvalidParameterError, ("link_mean_up, link_mean_down:",)),
    "u_max an int beyond float64": (lambda: make_scenario("paper-a", u_max=10**400), InvalidParameterError,
                                    ("u_max:", "> 0")),
    "variation an array": (lambda: make_scenario("constant", variation=np.array(["constant", "sinusoidal"])),
                           InvalidParameterError, ("variation:", "must be one of")),
    "variation unhashable": (lambda: make_scenario("constant", variation=_Unhashable()),
                             InvalidParameterError, ("variation:", "<unhashable>")),
    "link_model unhashable": (lambda: make_scenario("constant", link_model={"bernoulli": 1}),
                              InvalidParameterError, ("link_model:", "must be one of")),
    "x0 a dict": (lambda: make_scenario("paper-a", x0={"a": 1}), InvalidParameterError, ("x0:", "3 finite")),
    "x0 unhashable entries": (lambda: make_scenario("paper-a", x0=[_Unhashable()] * 3), InvalidParameterError,
                              ("x0:", "3 finite")),
    "graph a dict": (lambda: make_scenario("constant", graph={(0, 1): 1}), GraphError,
                     ("graph:", "expected")),
    "graph_params value unhashable": (
        lambda: make_scenario("constant", graph="erdos-renyi", graph_params={"p": _Unhashable()}),
        InvalidParameterError, ("p:", "(0, 1]")),
    "graph_params not a dict": (lambda: make_scenario("constant", graph_params=[("p", 0.3)]),
                                InvalidParameterError, ("graph_params:", "dict")),
    "link_schedule of unhashables": (
        lambda: make_scenario("constant", link_model="schedule", link_schedule=[[(_Unhashable(), 1)]]),
        InvalidParameterError, ("link_schedule:", "list of undirected edges")),
    "n_agents 3e9": (lambda: make_scenario("constant", n_agents=3_000_000_000), MemoryLimitError,
                     ("n_agents:", "3000000000 agents", "needs about", "CONSENSUS_ENV_MEMORY_LIMIT")),
    "edge-list label 2**40": (lambda: make_graph([(0, 1), (1, 2**40)]), GraphError,
                              ("graph:", "disconnected", "in no edge")),
    "edge-list label 1e7 through a scenario": (
        lambda: make_scenario("constant", graph=[(0, 1), (1, 10**7)]), GraphError,
        ("graph:", "disconnected")),
    "delay_steps beyond memory": (lambda: make_scenario("constant", delay_steps=10**12), MemoryLimitError,
                                  ("delay_steps:", "needs about")),
    "schedule period below dt / 2**52": (
        lambda: ce.parallel_env("constant", n_agents=4, link_model="schedule", link_schedule=[[(0, 1)]],
                                link_schedule_period=1e-300),
        InvalidParameterError, ("link_schedule_period:", "too short")),
}


@pytest.mark.parametrize("case", list(PROBE_CASES))
def test_library_probe_is_a_one_line_typed_error(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONSENSUS_ENV_MEMORY_LIMIT", "8G")  # the same limit on every machine
    fn, exc, words = PROBE_CASES[case]
    msg = raises(exc, fn, *words)
    assert "\n" not in msg and isinstance(exc(), ConsensusEnvError)


def test_library_probes_that_now_mean_something() -> None:
    """The probes whose input has a documented meaning: they run, with that meaning."""
    assert make_graph(nx.MultiGraph([(0, 1), (1, 2)])).edges.tolist() == [[0, 1], [1, 2]]
    assert make_graph(nx.MultiGraph([(0, 1), (1, 2), (2, 3), (3, 0)])) == make_graph("ring", 4)
    assert make_graph("grid", 4, rows=np.int64(2)) == make_graph("grid", 4, rows=2)
    assert make_graph("small-world", 6, k=np.int64(2)).m == 6
    env = ce.parallel_env("constant", quantisation_step=1e-320, obs_dtype=np.float64)
    obs, _ = env.reset(seed=0)
    assert max(abs(float(v)) for o in obs.values() for v in o) < 10  # not +-1e6


# ============================================================================ engine probes
# In-process probes of the same pass whose fix belongs to the environment engine (core, envs,
# simulate).
def test_engine_simulate_policy_of_the_wrong_shape() -> None:
    raises(ConsensusEnvError, lambda: simulate("paper-a", lambda t, x, r: np.zeros(2), horizon=0.1, dt=0.01),
           "policy", "(3,)")


def test_engine_simulate_negative_seed() -> None:
    raises(InvalidParameterError, lambda: simulate("paper-a", horizon=0.1, dt=0.01, seed=-1), "seed:", ">= 0")


def test_engine_simulate_batch_without_seeds() -> None:
    no_seeds: Any = None
    raises(InvalidParameterError, lambda: simulate_batch("paper-a", horizon=0.1, dt=0.01, seeds=no_seeds),
           "seeds:")


def test_engine_unknown_reset_option() -> None:
    """The Gymnasium envs refuse an unknown reset option; the PettingZoo env accepts and ignores
    options, as PettingZoo's own API test requires (it passes ``{"options": 1}``)."""
    raises(UnknownParameterError, lambda: ConsensusGymEnv("paper-a").reset(seed=0, options={"bogus": 1}),
           "bogus", "allowed")
    ce.parallel_env("paper-a").reset(seed=0, options={"bogus": 1})


def test_engine_space_of_an_unknown_agent() -> None:
    env = ce.parallel_env("paper-a")
    raises(ConsensusEnvError, lambda: env.observation_space("bob"), "bob", "agent_0")


def test_engine_bool_array_action_in_an_all_array_dict() -> None:
    env = parallel_view()
    acts = {a: np.zeros(1, np.float32) for a in env.agents}
    acts["agent_0"] = np.array([True])
    raises(InvalidActionError, lambda: env.step(acts), "agent_0", "bool")


def test_engine_torch_tensor_with_grad_as_an_action() -> None:
    torch = pytest.importorskip("torch")
    env, plain = parallel_view(), parallel_view()
    try:
        obs, *_ = env.step({a: torch.zeros(1, requires_grad=True) for a in env.agents})
    except ConsensusEnvError as exc:  # a typed refusal that names the agent; anything else is not
        assert "agent_" in str(exc)
    else:  # read as its values: the same step as a zero numpy action
        want, *_ = plain.step({a: np.zeros(1, np.float32) for a in plain.agents})
        for a in want:
            np.testing.assert_array_equal(obs[a], want[a])
