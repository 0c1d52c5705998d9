"""Memory estimates and limits (consensus_env.limits): the estimates bound the measured peak
(tracemalloc) from above without being absurd, the limit follows the available memory or the
override, and what cannot fit is refused with a typed error before anything large is allocated."""

from __future__ import annotations

import os
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from consensus_env import limits
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import GraphError, InvalidParameterError, MemoryLimitError
from consensus_env.graphs import make_graph
from consensus_env.scenarios import make_scenario


def traced_peak(fn: Callable[[], Any]) -> int:
    """Peak bytes allocated (numpy and Python) while ``fn`` runs."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize(("family", "n"), [("ring", 20000), ("grid", 20000), ("complete", 300),
                                           ("scale-free", 20000), ("erdos-renyi", 2000), ("star", 20000),
                                           ("small-world", 20000)])
def test_graph_estimate_bounds_the_measured_peak(family: str, n: int) -> None:
    graph = make_graph(family, n)

    def build() -> None:
        g = make_graph(family, n)
        _ = g.row, g.degrees, g.reverse_edge, g.undirected_index, g.slot

    peak = traced_peak(build)
    est = limits.graph_bytes(graph.n, graph.m, networkx=True)
    assert peak <= est <= 10 * peak, (peak, est)


ENV_CASES: dict[str, tuple[int, dict[str, Any], dict[str, Any]]] = {
    # label: (batch size, scenario overrides, env options)
    "ring, rk4": (8, {"name": "constant", "n_agents": 2000}, {}),
    "time-varying": (8, {"name": "time-varying", "n_agents": 2000}, {}),
    "smooth-random": (8, {"name": "time-varying", "n_agents": 2000, "variation": "smooth-random"}, {}),
    "exact": (8, {"name": "constant", "n_agents": 60}, {}),
    "complete, exact": (8, {"name": "constant", "graph": "complete", "n_agents": 60}, {}),
    "star": (4, {"name": "constant", "graph": "star", "n_agents": 300}, {"substeps": 8, "method": "rk4"}),
    "links": (4, {"name": "constant", "n_agents": 500, "link_model": "bernoulli"}, {}),
    "delay and noise": (4, {"name": "constant", "n_agents": 2000, "delay_steps": 50, "obs_noise_std": 0.1},
                        {}),
}


@pytest.mark.parametrize("case", list(ENV_CASES))
def test_env_estimate_bounds_the_measured_peak(case: str) -> None:
    b, overrides, options = ENV_CASES[case]
    sc = make_scenario(**overrides)

    def run() -> None:
        env = BatchedConsensusEnv(sc, batch_size=b, max_cycles=5, **options)
        env.seed_rows(range(b), list(range(b)))
        env.reset_rows(np.arange(b))
        for _ in range(3):
            env.step_observe(np.random.default_rng(0).uniform(-1, 1, (b, sc.n_agents)))

    run()  # compiles the kernels once, outside the measurement
    peak = traced_peak(run)
    est = limits.scenario_bytes(sc, batch_size=b, method="auto")
    assert peak <= est <= 10 * peak, (peak, est)


def test_parse_size_and_format() -> None:
    assert limits.parse_size("64G") == 64 * 1024**3
    assert limits.parse_size("512m") == 512 * 1024**2
    assert limits.parse_size("1.5KiB") == 1536
    assert limits.parse_size("1000") == 1000
    for bad in ("", "G", "-1G", "nanG", "lots"):
        with pytest.raises((ValueError, IndexError)):
            limits.parse_size(bad)
    assert limits.format_bytes(1.5e12) == "1.5 TB" and limits.format_bytes(999) == "999 B"
    assert limits.format_bytes(float("inf")) == "more than any machine has"


def test_default_limit_is_half_the_available_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    avail = limits.available_bytes()
    if avail is None:
        pytest.skip("available memory cannot be read here")
    if os.path.exists("/proc/meminfo"):  # read independently
        with open("/proc/meminfo", encoding="ascii") as f:
            meminfo = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in f}
        assert avail <= meminfo["MemTotal"]
        expected = meminfo["MemAvailable"]
        cgroup = Path("/sys/fs/cgroup")  # a cgroup v2 limit caps it at the cgroup's headroom
        if (cgroup / "memory.max").is_file() and (cgroup / "memory.current").is_file():
            cap = (cgroup / "memory.max").read_text(encoding="ascii").strip()
            if cap != "max":
                used = int((cgroup / "memory.current").read_text(encoding="ascii").strip())
                expected = min(expected, max(int(cap) - used, 0))
        assert avail == pytest.approx(expected, rel=0.2)
    limit, source = limits.memory_limit()
    assert limit == pytest.approx(avail / 2, rel=0.2) and "50% of the" in source


def test_override_raises_lowers_or_switches_off_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(limits.ENV_VAR, "1K")
    with pytest.raises(MemoryLimitError, match=r"n_agents: a 'ring' graph on 50 agents needs about .* "
                                               r"limit of 1.02 kB \(CONSENSUS_ENV_MEMORY_LIMIT=1K\)"):
        make_graph("ring", 50)
    # cheap checks come first: a disconnected edge list is a GraphError whatever the limit
    with pytest.raises(GraphError, match="disconnected"):
        make_graph([(0, 1), (1, 2**40)])
    monkeypatch.setenv(limits.ENV_VAR, "off")
    assert limits.memory_limit()[0] is None
    make_graph("ring", 50)
    monkeypatch.setenv(limits.ENV_VAR, "plenty")
    with pytest.raises(MemoryLimitError, match=r"CONSENSUS_ENV_MEMORY_LIMIT: must be a size in bytes"):
        make_graph("ring", 50)


def test_scenarios_that_cannot_fit_are_refused_naming_the_parameter(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(limits.ENV_VAR, "1G")
    with pytest.raises(MemoryLimitError, match=r"^n_agents: a 'ring' graph on 3000000000 agents"):
        make_scenario("constant", n_agents=3_000_000_000)
    with pytest.raises(MemoryLimitError, match=r"^delay_steps: one episode of scenario 'constant' .*"
                                               r"delay_steps=1000000000000"):
        make_scenario("constant", delay_steps=10**12)
    with pytest.raises(MemoryLimitError, match=r"^delay_steps: .* more than any machine has"):
        make_scenario("constant", delay_steps=10**400)
    with pytest.raises(MemoryLimitError, match=r"^link_model: one episode .* link_model='markov'"):
        make_scenario("constant", n_agents=20000, link_model="markov")
    with pytest.raises(MemoryLimitError, match=r"^n_agents: one episode .* max degree 19999"):
        make_scenario("constant", graph="star", n_agents=20000)  # (n, max degree) observations
    assert issubclass(MemoryLimitError, InvalidParameterError)
    monkeypatch.setenv(limits.ENV_VAR, "off")
    make_scenario("constant", delay_steps=10**12)  # the user means it: nothing is allocated yet


def test_check_scenario_names_the_batch_size_for_many_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(limits.ENV_VAR, "100M")
    sc = make_scenario("constant", n_agents=1000)
    limits.check_scenario(sc, batch_size=1)
    with pytest.raises(MemoryLimitError, match=r"^batch_size, n_agents: 100000 rows of scenario 'constant'"):
        limits.check_scenario(sc, batch_size=100_000)


def test_engine_refuses_a_batch_that_cannot_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(limits.ENV_VAR, "64M")
    with pytest.raises(MemoryLimitError, match="batch_size"):
        BatchedConsensusEnv("constant", n_agents=1000, batch_size=20_000)


# ---------------------------------------------------------------------------- work per step
def test_substeps_beyond_the_limit_are_refused_before_anything_runs() -> None:
    """An explicit ``substeps`` beyond :data:`limits.MAX_SUBSTEPS` (RK4 steps per env step) is
    refused at construction, naming ``substeps``, the limit and how to ask for a smaller run; at
    the limit it is accepted (and steps)."""
    from consensus_env import parallel_env
    from consensus_env.core import MAX_AUTO_SUBSTEPS

    assert limits.MAX_SUBSTEPS >= 10 * MAX_AUTO_SUBSTEPS  # room above anything "auto" picks
    for build in (lambda s: parallel_env("paper-a", method="rk4", substeps=s),
                  lambda s: BatchedConsensusEnv("time-varying", batch_size=2, substeps=s)):
        for s in (10**12, limits.MAX_SUBSTEPS + 1, 10**400):
            with pytest.raises(InvalidParameterError) as info:
                build(s)
            msg = str(info.value)
            assert msg.startswith("substeps: ") and f"at most {limits.MAX_SUBSTEPS}" in msg, msg
            assert "substeps='auto'" in msg and limits.WORK_ENV_VAR in msg and "\n" not in msg, msg
    env = parallel_env("paper-a", method="rk4", substeps=limits.MAX_SUBSTEPS, max_cycles=1)
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 0.0))


def test_work_per_step_beyond_the_limit_is_refused_naming_the_sizes(monkeypatch: pytest.MonkeyPatch) -> None:
    """One step's work, ``substeps * (B (n + E) + SUBSTEP_OVERHEAD)`` for RK4 and ``B (2 n^2 + n)`` for
    the exact method (counted independently here), beyond the limit is refused before the core
    allocates its state; ``CONSENSUS_ENV_WORK_LIMIT`` raises the limit or switches it off."""
    from consensus_env.core import ConsensusCore

    g = make_graph("ring", 100)  # n = 100, E = 200 directed edges
    rk4 = 10 * (50 * (100 + 200) + limits.SUBSTEP_OVERHEAD)
    assert limits.step_work(g.n, g.num_directed_edges, batch_size=50, method="rk4", substeps=10) == rk4
    assert limits.step_work(g.n, g.num_directed_edges, batch_size=50, method="exact", substeps=1) == \
        50 * (2 * 100 * 100 + 100)
    monkeypatch.setenv(limits.WORK_ENV_VAR, str(rk4 - 1))
    with pytest.raises(InvalidParameterError) as info:
        ConsensusCore(g, batch_size=50, dt=0.01, method="rk4", substeps=10)
    msg = str(info.value)
    assert msg.startswith("batch_size, n_agents, substeps: ") and f"{rk4:.3g}" in msg, msg
    assert limits.WORK_ENV_VAR in msg and "\n" not in msg
    with pytest.raises(InvalidParameterError, match=r"^batch_size, n_agents, substeps: "):
        BatchedConsensusEnv("constant", n_agents=100, batch_size=50, method="rk4", substeps=10)
    monkeypatch.setenv(limits.WORK_ENV_VAR, str(rk4))
    ConsensusCore(g, batch_size=50, dt=0.01, method="rk4", substeps=10)  # at the limit: accepted
    monkeypatch.setenv(limits.WORK_ENV_VAR, "off")
    assert limits.work_limit()[0] is None
    ConsensusCore(g, batch_size=50, dt=0.01, method="rk4", substeps=limits.MAX_SUBSTEPS + 1)  # off: all
    monkeypatch.setenv(limits.WORK_ENV_VAR, "lots")
    with pytest.raises(InvalidParameterError, match=r"CONSENSUS_ENV_WORK_LIMIT: must be a number"):
        ConsensusCore(g, batch_size=1, dt=0.01)


def test_the_default_work_limit_admits_every_benchmark_task() -> None:
    """Nothing the benchmark or the defaults run comes near the limit: every v1 task at its
    training batch of 64 rows."""
    from consensus_env.benchmark import get_task, list_tasks

    limit, _ = limits.work_limit()
    assert limit is not None
    for name in list_tasks():
        core = BatchedConsensusEnv(batch_size=64, **get_task(name).make_env_kwargs()).core
        work = limits.step_work(core.graph.n, core.graph.num_directed_edges, batch_size=64,
                                method=core.method, substeps=core.substeps)
        assert work < limit / 10, (name, work)


def test_simulate_batch_refuses_too_many_seeds_before_walking_them() -> None:
    """``seeds`` of 10^10 rows (a range, or any sequence) is refused by the memory check before a
    single seed is read; a range too long for ``len()`` too."""
    from collections.abc import Sequence

    from consensus_env.simulate import simulate_batch

    class Seeds(Sequence[int]):
        reads = 0

        def __len__(self) -> int:
            return 10**10

        def __getitem__(self, i: Any) -> Any:
            Seeds.reads += 1
            if Seeds.reads > 100:
                raise AssertionError("the seeds were walked before the size was checked")
            return 0

    for seeds in (Seeds(), range(10**10), range(10**30), range(0, 10**30, 7)):
        with pytest.raises(MemoryLimitError, match=r"^horizon, dt, seeds: a trajectory of 11 steps x "):
            simulate_batch("paper-a", horizon=0.1, dt=0.01, seeds=seeds)
    assert Seeds.reads == 0
