"""``consensus-bench``: agent-steps per second of every hot path, the alternatives in the same run.

One agent-step is one agent advanced by one ``dt`` (a step of ``B`` environments of ``n`` agents
is ``B n`` agent-steps). Every figure is the best of ``--repeats`` timed runs of about
``--seconds / --repeats`` each, after a warm-up call (which also compiles the numba kernels on a
first run; their compile time is printed). Sections:

* ``parallel``: the PettingZoo parallel env (dict API, random actions, reset when an episode
  ends) at ``n = 3`` and ``30``; MPE2's ``simple_spread`` (``simple_spread_v4`` of mpe2 >= 1.2,
  else ``simple_spread_v3``; ``N = 3``, the same loop) when ``mpe2`` is installed, and the ratio
  per agent-step. A comparison that cannot run is a row ``skipped: reason`` (and exit status 1
  with ``--compare``).
* ``vector``: the native Gymnasium vector env, ``B = 1, 64, 1024`` x ``n = 3, 10, 100`` (ring),
  constant and time-varying (sinusoidal) coefficients drawn per environment, method ``auto``
  (exact for constant ``n <= 64``, else RK4), plus the numpy fallback at the largest size.
* ``sb3``: :class:`~consensus_env.wrappers.sb3.SharedPolicyVecEnv` against SuperSuit's generic
  path (``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1(..., base_class=
  "stable_baselines3")``) on our own parallel env at the same ``B`` (``paper-a``, ``n = 3``; when
  ``supersuit`` is installed), and the ratios; then the adapter alone on the vector env's grid
  (``B`` x ``n = 3, 10, 100`` x constant / time-varying coefficients drawn per environment).
* ``core``: :class:`~consensus_env.core.ConsensusCore` alone at ``n = 10^3, 10^4, 10^5``
  (small-world graphs, degree 4), ``B = 1``, compiled and numpy, with the cost ratio per 10x
  edges. ``u = 0``, the initial state put back every :data:`RESTORE_EVERY` steps
  (:func:`bounded_stepper`): the uncontrolled plant leaves the divergence bound after ~10^3
  steps, and a diverged row's steps are the guard's, not the step's (as in ``torch``).
* ``adaptive``: :meth:`AdaptiveController.predict` on the vector env's observation batches
  (its default backend; the numpy reference at the smallest and the largest size).
* ``torch``: :class:`~consensus_env.core.ConsensusCore` on the torch backend
  (:mod:`consensus_env.backends.torch`) on the CPU, and on the GPU when torch sees one.
* ``training`` (opt-in: ``--sections training``; it trains for minutes and needs the
  ``benchmarl`` extra): end-to-end learning, collection + updates, in agent-steps/s
  (:mod:`training.perf.throughput`): BenchMARL MAPPO and IPPO on the native TorchRL env (as
  they ship, and with SB3's PPO details: ``native-*-sb3ppo``), SB3 PPO
  (the same minibatch, and SB3's default of 64), BenchMARL MAPPO on TorchRL's generic
  ``PettingZooWrapper``, beside the learner's bound (forward + backward + Adam of the same
  networks on a synthetic minibatch, per pass); each learner's held-out score, the zero input's,
  and the ratios as rows. A learner whose library is missing is a row ``skipped: reason``.

A memory-bandwidth probe (a large numpy copy, bytes read + written per second) and, per row,
the bytes each agent-step must at least move (model in :func:`core_bytes`, :func:`env_bytes`)
give the distance to the machine's limit. ``--quick`` runs in under a minute; ``--smoke`` uses
tiny sizes (for tests). ``--targets`` prints the levels the package is measured against
(:data:`TARGETS`) beside the measured values. ``--json PATH`` writes everything (checked before
measuring). No figure is asserted anywhere.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

import consensus_env as ce
from baselines.adaptive import AdaptiveController
from baselines.base import make_context
from consensus_env.backends import numba as kernels
from consensus_env.core import ConsensusCore
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import make_scenario
from training import cli
from training.args import check_finite, check_seed, comma_list, flag, option
from training.files import PROBE_BYTES, check_writable, write_text
from training.perf import throughput
from training.perf.timing import (
    Timing,
    bandwidth_probe,
    bounded_stepper,
    core_bytes,
    cycling,
    diverged_note,
    env_bytes,
    measure,
    measure_group,
    numpy_fallback,
)

PROG = "consensus-bench"


#: Every section of ``consensus-bench``, in the order they run; ``training`` (it trains, and needs
#: the ``benchmarl`` extra) runs only when asked for: it is not in :data:`DEFAULT_BENCH_SECTIONS`.
BENCH_SECTIONS = ("parallel", "sb3", "vector", "core", "adaptive", "torch", "training")
DEFAULT_BENCH_SECTIONS = tuple(s for s in BENCH_SECTIONS if s != "training")


@dataclass
class BenchArgs:
    """``consensus-bench``: agent-steps per second of every hot path, the alternatives in the same run."""

    quick: bool = option("short timings, SuperSuit at B=1024 skipped (under a minute)", False, group="mode")
    smoke: bool = option("tiny sizes, for tests (seconds)", False, group="mode")
    json: str | None = option("also write the results as JSON", None, metavar="PATH")
    seconds: float | None = option("time budget per figure (default 1.5; quick 0.3; smoke 0.05)", None)
    repeats: int = option("timed runs per figure; the best counts", 3)
    sections: tuple[str, ...] = option(
        f"comma-separated subset of {', '.join(BENCH_SECTIONS)} (training: opt-in, it trains for minutes "
        "and needs the benchmarl extra)", DEFAULT_BENCH_SECTIONS, convert=comma_list(BENCH_SECTIONS),
        metavar="LIST")
    training_repeats: int = option("runs of each learner of the training section, in turn; the median "
                                   "rate counts", 1, metavar="R")
    compare: bool | None = option(
        "MPE2 and SuperSuit beside ours: by default where installed (a 'skipped: reason' row "
        "otherwise); --compare: required, exit status 1 when one cannot run; --no-compare: skip them",
        None, show_default=False)
    targets: bool = option("print the levels each figure is measured against", False)
    seed: int = option("seed of the scenarios and actions", 0)

    def validate(self) -> None:
        for name in ("repeats", "training_repeats"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"{flag(name)}: must be >= 1, got {getattr(self, name)}")
        if self.seconds is not None:
            check_finite("--seconds", self.seconds, low=0.0, low_open=True, high=3600.0)
        check_seed("--seed", self.seed)

#: The levels the benchmark measures the package against (``--targets`` prints each with its
#: measured value): ratios per agent-step against the generic alternatives, a rate, and how the
#: core's cost grows with the number of edges.
TARGETS = {
    "parallel_vs_mpe2": 10.0,  # ours / MPE2 simple_spread per agent-step, n = 3
    "vector_rk4_tv_rate": 13e6,  # agent-steps/s, B = 1024, n = 100, time-varying, RK4
    "sb3_vs_supersuit": 10.0,  # SharedPolicyVecEnv / SuperSuit path, same B
    "core_cost_per_10x_edges": 12.0,  # time ratio for 10x edges, 1e3 -> 1e5 agents
    "training_native_vs_bound": 0.5,  # BenchMARL MAPPO on the native env / the learner's bound
    "training_native_vs_sb3": 5.0,  # / SB3 PPO at the same passes per sample (either minibatch)
    "training_native_vs_generic": 10.0,  # / BenchMARL MAPPO over TorchRL's PettingZooWrapper
    "training_score_vs_sb3": 0.0,  # held-out return minus SB3's, the same agent-steps
}


@dataclass
class Bench:
    """What every section gets: ``cfg`` (sizes, :func:`sizes`), the time ``budget`` per figure,
    ``repeats``, whether to ``compare`` with the other libraries, the ``seed``; ``compile_s``
    adds up the kernels' warm-up seconds (excluded from the timings)."""

    cfg: dict[str, Any]
    budget: float
    repeats: int
    compare: bool | None
    seed: int
    compile_s: float = 0.0
    training_repeats: int = 1

    def measure(self, fn: Callable[[], Any], agents: int) -> Timing:
        return measure(fn, agents, self.budget, self.repeats)

    def measure_group(self, fns: Sequence[tuple[Callable[[], Any], int]]) -> list[Timing]:
        return measure_group(fns, self.budget, self.repeats)


@dataclass
class Row:
    """One measurement: ``rate`` agent-steps/s, ``step_s`` seconds per call of ``agents`` agent-steps."""

    section: str
    name: str
    params: dict[str, Any]
    rate: float
    step_s: float
    agents: int
    bytes_per_agent_step: float | None = None
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    cpu_s: float = float("nan")


# ---------------------------------------------------------------------------- sections
def _action_pool(env: Any, size: int, seed: int) -> list[dict[str, Any]]:
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(seed + i)
    return [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(size)]


def _parallel_stepper(env: Any, seed: int) -> Callable[[], None]:
    env.reset(seed=seed)

    def step(actions: dict[str, Any]) -> None:
        if not env.agents:
            env.reset()
        env.step(actions)

    return cycling(step, _action_pool(env, 64, seed))


def mpe_spread() -> tuple[str, Any] | tuple[None, str]:
    """MPE2's ``simple_spread`` as ``(name, module)`` (``simple_spread_v4`` in mpe2 >= 1.2,
    ``simple_spread_v3`` before), or ``(None, why it cannot be used)``."""
    try:
        import mpe2
    except ImportError:
        return None, "mpe2 not installed (pip install consensus_env[bench])"
    for name in ("simple_spread_v4", "simple_spread_v3"):
        try:
            return name, importlib.import_module(f"mpe2.{name}")
        except ImportError:
            continue
    version = getattr(mpe2, "__version__", "?")
    return None, f"mpe2 {version} has neither simple_spread_v4 nor simple_spread_v3"


def bench_parallel(b: Bench) -> list[Row]:
    """The PettingZoo parallel env at each ``parallel_n``; MPE2's simple_spread (N = 3) beside n = 3."""

    rows: list[Row] = []
    mpe_env: Any = None
    mpe_name = "mpe2 simple_spread"
    if b.compare is not False:
        name, found = mpe_spread()
        if name is None:
            rows.append(Row("parallel", mpe_name, {"n": 3}, float("nan"), float("nan"), 3,
                            note=f"skipped: {found}"))
        else:
            mpe_name = f"mpe2 {name}"
            try:
                mpe_env = found.parallel_env(N=3, max_cycles=1000)  # type: ignore[union-attr]
                _parallel_stepper(mpe_env, b.seed)()  # one step: the API is the one measured
            except Exception as exc:  # another library's env: any failure skips the comparison, loudly
                rows.append(Row("parallel", mpe_name, {"n": 3}, float("nan"), float("nan"), 3,
                                note=f"skipped: {name} failed ({type(exc).__name__}: {exc})"))
                mpe_env = None
    for n in b.cfg["parallel_n"]:
        env = ce.parallel_env("paper-a") if n == 3 else ce.parallel_env("constant", n_agents=n)
        mpe_row = None
        if n == 3 and mpe_env is not None:
            ours, theirs = b.measure_group([(_parallel_stepper(env, b.seed), n),
                                            (_parallel_stepper(mpe_env, b.seed), 3)])
            mpe_row = Row("parallel", mpe_name, {"n": 3, "max_cycles": 1000, "actions": "discrete (default)"},
                          theirs.rate, theirs.step_s, 3, note="interleaved with n=3", cpu_s=theirs.cpu_s)
        else:
            ours = b.measure(_parallel_stepper(env, b.seed), n)
        eng = env._engine
        by = core_bytes(n, eng.scenario.graph.num_directed_edges, method=eng.core.method, modes=0,
                        itemsize=8, batch=1) + env_bytes(n, eng.obs_size)
        scen = "paper-a" if n == 3 else f"constant ring n={n}"
        rows.append(Row("parallel", "consensus_v0.parallel_env", {"n": n, "scenario": scen,
                        "method": eng.core.method, "backend": eng.core.backend}, ours.rate, ours.step_s, n,
                        by, cpu_s=ours.cpu_s))
        if mpe_row is not None:
            rows.append(mpe_row)
    return sorted(rows, key=lambda r: r.name.startswith("mpe2"))  # ours first, MPE2 last


def bench_vector(b: Bench) -> list[Row]:
    """The native Gymnasium vector env on the ``batch`` x ``n`` grid, constant and time-varying."""

    cfg, seed = b.cfg, b.seed
    b.compile_s += warm_up(tuple(cfg["warm_batches"]))  # excluded from the timings
    rows = []
    configs = [(v, b, n, "auto") for v in ("constant", "time-varying")
               for b in cfg["batch"] for n in cfg["n"]]
    big_b, big_n = max(cfg["batch"]), max(cfg["n"])
    configs.append(("time-varying", big_b, big_n, "numpy"))
    for variation, batch, n, backend in configs:
        with numpy_fallback() if backend == "numpy" else contextlib.nullcontext():
            sc = make_scenario(variation, n_agents=n)
            env = ConsensusVectorEnv(batch, sc)
            env.reset(seed=seed)
            step = cycling(env.step, np.random.default_rng(seed).uniform(-1, 1, (8, batch, n)))
            t = b.measure(step, batch * n)
        core = env.core
        modes = core.coeffs.num_modes
        by = core_bytes(n, sc.graph.num_directed_edges, method=core.method, modes=modes, itemsize=8,
                        batch=batch) + env_bytes(n, env._engine.obs_size)
        rows.append(Row("vector", "ConsensusVectorEnv", {"B": batch, "n": n, "coefficients": variation,
                        "graph": "ring", "method": core.method, "backend": core.backend}, t.rate, t.step_s,
                        batch * n, by, note="numpy fallback" if backend == "numpy" else "", cpu_s=t.cpu_s))
        env.close()
    return rows


def bench_sb3(b: Bench) -> list[Row]:
    """:class:`SharedPolicyVecEnv` against SuperSuit's generic path at the same ``B``, then the
    adapter alone on the vector env's grid."""
    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    cfg, seed = b.cfg, b.seed
    ss: Any = None
    ss_missing = "supersuit not installed (pip install consensus_env[bench])"
    if b.compare is not False:
        with contextlib.suppress(ImportError):
            ss = importlib.import_module("supersuit")
    rows = []
    n = 3
    for batch in cfg["sb3_batch"]:
        acts = np.random.default_rng(seed).uniform(-1, 1, (8, batch * n, 1)).astype(np.float32)
        venv = SharedPolicyVecEnv(batch, "paper-a")
        venv.seed(seed)
        venv.reset()
        step = cycling(venv.step, acts)
        eng = venv._engine
        by = core_bytes(n, 4, method=eng.core.method, modes=0, itemsize=8, batch=batch)
        by += env_bytes(n, eng.obs_size)
        params = {"B": batch, "n": n, "scenario": "paper-a"}
        if ss is None:
            t = b.measure(step, batch * n)
            rows.append(Row("sb3", "SharedPolicyVecEnv", params, t.rate, t.step_s, batch * n, by,
                            cpu_s=t.cpu_s))
            if b.compare is not False:
                rows.append(Row("sb3", "supersuit concat_vec_envs_v1", {"B": batch, "n": n}, float("nan"),
                                float("nan"), batch * n, note=f"skipped: {ss_missing}"))
            continue
        sv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(ce.parallel_env("paper-a")), batch,
                                   num_cpus=0, base_class="stable_baselines3")
        sv.reset()  # (its seed() does not reach the PettingZoo env: see wrappers/sb3.py)
        ours, theirs = b.measure_group([(step, batch * n), (cycling(sv.step, acts), batch * n)])
        rows.append(Row("sb3", "SharedPolicyVecEnv", params, ours.rate, ours.step_s, batch * n, by,
                        cpu_s=ours.cpu_s))
        rows.append(Row("sb3", "supersuit concat_vec_envs_v1", {**params, "num_cpus": 0}, theirs.rate,
                        theirs.step_s, batch * n, note="interleaved with the adapter", cpu_s=theirs.cpu_s))
        sv.close()
    for variation in ("constant", "time-varying"):  # the adapter alone, on the vector env's grid
        for batch in cfg["sb3_batch"]:
            for n in cfg["n"]:
                sc = make_scenario(variation, n_agents=n)
                venv = SharedPolicyVecEnv(batch, sc)
                venv.seed(seed)
                venv.reset()
                acts = np.random.default_rng(seed).uniform(-1, 1, (8, batch * n, 1)).astype(np.float32)
                t = b.measure(cycling(venv.step, acts), batch * n)
                eng = venv._engine
                by = core_bytes(n, sc.graph.num_directed_edges, method=eng.core.method,
                                modes=eng.core.coeffs.num_modes, itemsize=8, batch=batch)
                by += env_bytes(n, eng.obs_size)
                rows.append(Row("sb3", "SharedPolicyVecEnv", {"B": batch, "n": n, "coefficients": variation,
                                "graph": "ring", "method": eng.core.method}, t.rate, t.step_s, batch * n, by,
                                cpu_s=t.cpu_s))
                venv.close()
    return rows


#: The core section's graphs: Watts-Strogatz small-world (degree 4, 10% of the edges rewired to
#: random far agents: the measured case) and its ring lattice (p = 0, every neighbour within 2 places),
#: which separates the cost of the edges from that of random memory access.
CORE_GRAPHS = {"small-world k=4 p=0.1": 0.1, "ring lattice k=4 (p=0)": 0.0}


def _core(n: int, seed: int, backend: str, batch: int = 1, p: float = 0.1) -> tuple[Any, Any]:
    sc = make_scenario("constant", graph="small-world", n_agents=n, graph_params={"k": 4, "p": p},
                       graph_seed=seed)
    core = ConsensusCore(sc.graph, batch_size=batch, dt=0.01, xi=sc.xi_array(), backend=backend,
                         divergence_bound=sc.divergence_bound)
    rng = np.random.default_rng(seed)
    draws = [sc.sample(rng) for _ in range(batch)]
    core.reset_rows(np.arange(batch), np.stack([d[0] for d in draws]), [d[1] for d in draws])
    return sc, core


def bench_core(b: Bench) -> list[Row]:
    """:class:`ConsensusCore` alone at each ``core_n``, compiled and numpy, with the cost ratio
    per 10x edges."""
    cfg, seed = b.cfg, b.seed
    rows = []
    backends = ["numba", "numpy"] if kernels.AVAILABLE else ["numpy"]
    for backend, (graph, p) in [(k, g) for k in backends for g in CORE_GRAPHS.items()]:
        if p != 0.1 and backend != backends[0]:
            continue  # the lattice for the default backend only
        cores = [_core(n, seed, backend, p=p) for n in cfg["core_n"]]
        steppers = [(bounded_stepper(core, np.zeros((1, sc.n_agents))), sc.n_agents) for sc, core in cores]
        results = b.measure_group(steppers)  # sizes interleaved: fair ratios
        prev: tuple[float, float, int] | None = None
        for (sc, core), (rate, sec, cpu) in zip(cores, results, strict=True):
            n, e = sc.n_agents, sc.graph.num_directed_edges
            extra: dict[str, Any] = {"edges": e}
            if prev is not None:
                extra["time_ratio"] = sec / prev[0]
                extra["edge_ratio"] = e / prev[2]
                extra["cost_per_10x_edges"] = 10.0 * (sec / prev[0]) / (e / prev[2])
                extra["cost_per_10x_edges_cpu"] = 10.0 * (cpu / prev[1]) / (e / prev[2])
            prev = (sec, cpu, e)
            by = core_bytes(n, e, method=core.method, modes=0, itemsize=8, batch=1)
            rows.append(Row("core", "ConsensusCore.step", {"n": n, "B": 1, "graph": graph,
                            "method": core.method, "backend": core.backend}, rate, sec, n, by, extra=extra,
                            note=diverged_note(core), cpu_s=cpu))
    return rows


def bench_adaptive(b: Bench) -> list[Row]:
    """:meth:`AdaptiveController.predict` on the vector env's observation batches."""

    cfg = b.cfg
    rows = []
    sizes = [(k, n, "auto") for k in cfg["batch"] for n in cfg["n"]]
    sizes += [(min(cfg["batch"]), min(cfg["n"]), "numpy"), (max(cfg["batch"]), max(cfg["n"]), "numpy")]
    for batch, n, backend in sizes:
        env = ConsensusVectorEnv(batch, make_scenario("time-varying", n_agents=n))
        env.reset(seed=b.seed)
        obs = env._engine.observe().reshape(batch * n, -1)
        ctrl = AdaptiveController(env, backend=backend)
        ctrl.reset()

        def predict(ctrl: Any = ctrl, obs: Any = obs) -> None:
            ctrl.predict(obs)

        t = b.measure(predict, batch * n)
        d = env._engine.observation_builder.max_degree
        # obs in (float32), the estimates in and out, the action; the numpy path's float64 copy
        by = 4 * obs.shape[1] + 2 * 8 * (1 + d) + 8 + (8 * obs.shape[1] if ctrl.backend == "numpy" else 0)
        rows.append(Row("adaptive", "AdaptiveController.predict", {"B": batch, "n": n, "graph": "ring",
                        "backend": ctrl.backend}, t.rate, t.step_s, batch * n, float(by),
                        note="the numpy reference" if backend == "numpy" else "", cpu_s=t.cpu_s))
        env.close()
    return rows


def bench_torch(b: Bench) -> list[Row]:
    """:class:`ConsensusCore` on the torch backend on the CPU, and on the GPU when torch sees one
    (its name in each row's ``extra["gpu"]``)."""
    cfg, seed = b.cfg, b.seed
    try:
        import torch
    except ImportError:
        return [Row("torch", "ConsensusCore.step", {"backend": "torch"}, float("nan"), float("nan"), 0,
                    note="skipped: torch not installed")]

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    rows = []
    big_b, n = max(cfg["batch"]), max(cfg["n"])
    sc = make_scenario("time-varying", n_agents=n)
    big_n = max(cfg["core_n"])
    big, _ = _core(big_n, seed, "numpy")
    cases = [("vector-sized batch", sc, big_b), ("core alone", None, 1)]
    for device in devices:
        for label, scen, batch in cases:
            if scen is None:
                graph, var, amp, nn = big.graph, "constant", 0.0, big_n
            else:
                graph, var, amp, nn = scen.graph, scen.variation, scen.amplitude, n
            core = ConsensusCore(graph, batch_size=batch, dt=0.01, variation=var, amplitude=amp,
                                 method="rk4", backend="torch", device=device)
            s = scen if scen is not None else make_scenario("constant", graph=graph)
            rng = np.random.default_rng(seed)
            draws = [s.sample(rng) for _ in range(batch)]
            core.reset_rows(np.arange(batch), np.stack([d[0] for d in draws]), [d[1] for d in draws])
            step = bounded_stepper(core, np.zeros((batch, nn)))
            t = b.measure(step, batch * nn)
            cpu_only = "no GPU visible: CPU only" if not torch.cuda.is_available() else ""
            rows.append(Row("torch", "ConsensusCore.step", {"device": device, "B": batch, "n": nn,
                            "case": label, "coefficients": var, "method": "rk4", "backend": "torch"}, t.rate,
                            t.step_s, batch * nn, core_bytes(nn, graph.num_directed_edges, method="rk4",
                                                             modes=core.coeffs.num_modes, itemsize=8,
                                                             batch=batch),
                            note=diverged_note(core) or cpu_only, extra={"gpu": gpu}, cpu_s=t.cpu_s))
    return rows


def training_config(mode: str, seed: int) -> throughput.ThroughputConfig:
    """The training section's measurement: ``smoke`` seconds (figures without meaning), ``quick``
    one iteration per learner, ``full`` :class:`~training.perf.throughput.ThroughputConfig`'s."""
    if mode == "smoke":
        return replace(throughput.ThroughputConfig.quick(), seed=seed)
    full = throughput.ThroughputConfig()
    return replace(full, seed=seed, iterations=1 if mode == "quick" else full.iterations)


def bench_training(b: Bench) -> list[Row]:
    """End-to-end learning of every learner of :mod:`training.perf.throughput` (one call = one
    iteration of collection + updates; for the bound one optimiser step, per pass), the zero
    input's score, and the ratios (rows whose ``extra["ratio"]`` holds the value)."""
    config = training_config(b.cfg["training"], b.seed)
    c = config
    params = {"task": c.task, "B": c.num_envs, "T": c.rollout_steps, "passes": c.epochs,
              "minibatch": c.minibatch, "mlp": "x".join(map(str, c.hidden))}
    missing = throughput.missing_libraries(c.learners)
    rows = [Row("training", name, params, float("nan"), float("nan"), 0, note=f"skipped: {why}")
            for name, why in missing.items()]
    config = replace(config, learners=tuple(n for n in c.learners if n not in missing))
    if not config.learners:
        return rows
    report = throughput.measure(config, b.training_repeats)
    results = {k: throughput.LearnerResult(**v) for k, v in report["results"].items()}
    for name, r in results.items():
        per_call = r.agent_steps / r.iterations
        extra = {"agent_steps": r.agent_steps, "seconds": r.seconds, "iterations": r.iterations,
                 "rates": r.rates, "test_return": r.test_return}
        if name == "bound":
            rows.append(Row("training", "learner bound", params, r.rate, per_call / r.rate, round(per_call),
                            note="fwd+bwd+Adam, synthetic batch, per pass", extra=extra))
        else:
            rows.append(Row("training", name, {**params, "iterations": r.iterations}, r.rate,
                            per_call / r.rate, round(per_call), extra=extra))
    rows.append(Row("training", "zero input", {"task": c.task}, float("nan"), float("nan"), 0,
                    note="score only: the do-nothing policy", extra={"test_return": report["zero_return"]}))
    for key, top, bottom in throughput.RATIOS:
        if key in report["ratios"]:
            rows.append(Row("training", f"{top} / {bottom}", {}, float("nan"), float("nan"), 0,
                            note="agent-steps/s ratio", extra={"ratio": report["ratios"][key]}))
    for key, name in throughput.SCORES:
        if key in report["ratios"]:
            rows.append(Row("training", f"{name} - sb3-ppo", {}, float("nan"), float("nan"), 0,
                            note="held-out return difference, the same agent-steps",
                            extra={"ratio": report["ratios"][key]}))
    return rows


# ---------------------------------------------------------------------------- report
def sizes(args: BenchArgs) -> dict[str, Any]:
    """The sizes of each section; ``warm_batches``: the batch sizes the vector section warms the
    kernels up for (4096: the parallel kernels, which the smoke sizes never reach)."""
    if args.smoke:
        return {"parallel_n": [3, 30], "batch": [1, 4], "n": [3, 10], "sb3_batch": [1, 4],
                "core_n": [100, 1000], "bandwidth_mb": 16, "warm_batches": (), "training": "smoke"}
    return {"parallel_n": [3, 30], "batch": [1, 64, 1024], "n": [3, 10, 100],
            "sb3_batch": [1, 64] if args.quick else [1, 64, 1024], "core_n": [1000, 10000, 100000],
            "bandwidth_mb": 128 if args.quick else 512, "warm_batches": (4096,),
            "training": "quick" if args.quick else "full"}


def warm_up(batches: tuple[int, ...] = (1,)) -> float:
    """Compile (or load from numba's cache) the kernels for these batch sizes (``1``: the serial
    ones; ``4096``: the parallel ones, which start numba's thread pool); returns the seconds."""
    if not kernels.AVAILABLE:
        return 0.0

    t0 = time.perf_counter()
    g = make_graph("ring", 5)
    for variation, method in (("constant", "exact"), ("constant", "rk4"), ("sinusoidal", "rk4")):
        sc = make_scenario("time-varying" if variation != "constant" else "constant", graph=g)
        for b in batches:
            core = ConsensusCore(g, batch_size=b, dt=0.01, variation=variation,
                                 amplitude=0.2 if variation != "constant" else 0.0, method=method)
            rng = np.random.default_rng(0)
            draws = [sc.sample(rng) for _ in range(b)]
            core.reset_rows(np.arange(b), np.stack([d[0] for d in draws]), [d[1] for d in draws])
            core.step(np.zeros((b, 5)))
    ob = LocalObservation(g)
    for b in batches:
        ob.build(np.zeros((2 * b, 5)), np.zeros((2 * b, 5)))
        for a in (None, np.zeros((2 * b, 5))):  # the post-step pass without and with the local reward
            kernels.post_step(np.zeros((2 * b, 5)), np.zeros((2 * b, 5)), a, np.zeros((2 * b, 1)), 1.0, 0.01,
                              a is not None)

    for name in ("paper-a", "time-varying"):  # the fused environment steps (exact, RK4)
        for b in batches:
            for agent_rows in (False, True):  # (True: the SB3 adapter's layout)
                eng = BatchedConsensusEnv(name, batch_size=b, agent_rows=agent_rows,
                                          reward_dtype=np.float32 if agent_rows else np.float64)
                eng.reset_rows(np.arange(b))
                for dtype in (np.float64, np.float32):  # (SB3 hands the adapter float32 actions)
                    eng.step_observe(np.zeros((b * eng.n, 1) if agent_rows else (b, eng.n), dtype))

    ctrl = AdaptiveController(make_context("paper-a"))  # the compiled adaptive law
    ctrl.reset()
    ctrl.predict(np.zeros((3, ctrl.observation_builder.size)))
    return time.perf_counter() - t0


def machine_info() -> dict[str, Any]:
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    info: dict[str, Any] = {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
                            "numpy": np.__version__, "numba": None, "threads": kernels.num_threads()}
    if kernels.AVAILABLE:
        import numba

        info["numba"] = numba.__version__
    try:  # torch itself is imported by the torch section only (it starts its own thread pool)
        info["torch"] = importlib.metadata.version("torch")
    except importlib.metadata.PackageNotFoundError:
        info["torch"] = None
    info["gpu"] = None  # filled in by the torch section
    with contextlib.suppress(OSError):
        info["load_average"] = [round(v, 2) for v in os.getloadavg()]
    return info


def _fmt_rate(v: float) -> str:
    if not np.isfinite(v):
        return "-"
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if v >= scale:
            return f"{v / scale:7.2f} {unit}"
    return f"{v:7.1f}  "


def _params(p: dict[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in p.items())


def targets(rows: list[Row], bandwidth: float) -> list[dict[str, Any]]:
    """Each level of :data:`TARGETS` the package is measured against, with the measured value, the
    level and met / MISSED / n/a (not measured in this run) / info (shown for comparison)."""
    out: list[dict[str, Any]] = []

    def find(section: str, name: str, **params: Any) -> Row | None:
        for r in rows:
            if (r.section == section and r.name == name
                    and all(r.params.get(k) == v for k, v in params.items())
                    and not r.note.startswith("skipped") and r.note != "numpy fallback"):
                return r
        return None

    ours = find("parallel", "consensus_v0.parallel_env", n=3)
    mpe = next((r for r in rows if r.name.startswith("mpe2") and not r.note.startswith("skipped")), None)
    ratio = ours.rate / mpe.rate if ours and mpe else float("nan")
    out.append({"target": "parallel env n=3 vs MPE2 simple_spread (per agent-step)", "value": ratio,
                "value_cpu": mpe.cpu_s / ours.cpu_s if ours and mpe else float("nan"),
                "threshold": TARGETS["parallel_vs_mpe2"], "unit": "x"})
    vec = [r for r in rows if r.section == "vector" and r.params.get("coefficients") == "time-varying"
           and r.note != "numpy fallback"]
    big = max(vec, key=lambda r: (r.params["B"], r.params["n"])) if vec else None
    where = f"B={big.params['B']} n={big.params['n']}" if big else "B=? n=?"
    out.append({"target": f"vector env {where} time-varying RK4 (agent-steps/s)",
                "value": big.rate if big else float("nan"),
                "threshold": TARGETS["vector_rk4_tv_rate"], "unit": "/s",
                "applies": bool(big and big.params["B"] == 1024 and big.params["n"] == 100)})
    for r in rows:
        if r.section == "sb3" and r.name == "SharedPolicyVecEnv" and r.params.get("scenario") == "paper-a":
            ss = find("sb3", "supersuit concat_vec_envs_v1", B=r.params["B"])
            out.append({"target": f"SB3 adapter vs SuperSuit path, B={r.params['B']}",
                        "value": r.rate / ss.rate if ss else float("nan"),
                        "value_cpu": ss.cpu_s / r.cpu_s if ss else float("nan"),
                        "threshold": TARGETS["sb3_vs_supersuit"], "unit": "x"})
    default = "numba" if kernels.AVAILABLE else "numpy"
    core = [r for r in rows if r.section == "core" and r.params.get("backend") == default]
    for r in core:
        if "cost_per_10x_edges" in r.extra:
            lattice = CORE_GRAPHS[r.params["graph"]] == 0.0  # for comparison, not a target
            out.append({"target": f"core cost per 10x edges, n -> {r.params['n']} ({r.params['backend']}"
                                  + (", ring lattice: for comparison)" if lattice else ")"),
                        "value": r.extra["cost_per_10x_edges"], "unit": "x", "lower_is_better": True,
                        "value_cpu": r.extra["cost_per_10x_edges_cpu"],
                        "threshold": TARGETS["core_cost_per_10x_edges"], "info": lattice})
    out += training_targets(rows)
    for t in out:
        v, th = t["value"], t["threshold"]
        if not np.isfinite(v) or not t.get("applies", True):
            t["status"] = "n/a"
        elif t.get("info"):
            t["status"] = "info"
        else:
            t["status"] = "met" if (v <= th if t.get("lower_is_better") else v >= th) else "MISSED"
    return out


def training_targets(rows: list[Row]) -> list[dict[str, Any]]:
    """The training section's levels (:data:`TARGETS` ``training_*``), from its ratio rows."""
    ratio = {r.name: r.extra["ratio"] for r in rows if r.section == "training" and "ratio" in r.extra}

    def get(key: str) -> float:
        return float(ratio.get(key, float("nan")))

    levels = (("native MAPPO / learner bound (agent-steps/s)", "native-mappo / bound", "native_vs_bound"),
              ("native MAPPO / SB3 PPO, same minibatch", "native-mappo / sb3-ppo", "native_vs_sb3"),
              ("native MAPPO / SB3 PPO, SB3's minibatch 64", "native-mappo / sb3-ppo-64", "native_vs_sb3"),
              ("native / generic PettingZooWrapper MAPPO", "native-mappo / generic-mappo",
               "native_vs_generic"),
              ("held-out return, native MAPPO - SB3 PPO", "native-mappo - sb3-ppo", "score_vs_sb3"),
              ("native MAPPO, SB3's PPO details / SB3 PPO, same minibatch", "native-mappo-sb3ppo / sb3-ppo",
               "native_vs_sb3"),
              ("held-out return, native IPPO - SB3 PPO", "native-ippo - sb3-ppo", "score_vs_sb3"),
              ("held-out return, native MAPPO, SB3's PPO details - SB3 PPO", "native-mappo-sb3ppo - sb3-ppo",
               "score_vs_sb3"),
              ("held-out return, native IPPO, SB3's PPO details - SB3 PPO", "native-ippo-sb3ppo - sb3-ppo",
               "score_vs_sb3"))
    return [{"target": f"training: {what}", "value": get(row), "threshold": TARGETS[f"training_{key}"],
             "unit": "return" if key == "score_vs_sb3" else "x"} for what, row, key in levels]


def _fmt_target(value: float, unit: str) -> str:
    if not np.isfinite(value):
        return "-"
    return f"{value:.3g}/s" if unit == "/s" else f"{value:+.3g}" if unit == "return" else f"{value:.2f}x"


def report(rows: list[Row], bandwidth: float, info: dict[str, Any], compile_s: float,
           goals: list[dict[str, Any]] | None = None) -> str:
    """The printed table; the comparisons of the same run; the skipped comparisons with their
    reasons; with ``goals``, the levels the figures are measured against."""
    lines = [f"consensus-bench  cpu: {info['cpu']} ({info['cores']} cores, {info['threads']} numba threads)  "
             f"numpy {info['numpy']}  numba {info['numba']}  torch {info.get('torch')}  "
             f"gpu: {info.get('gpu') or 'none'}",
             f"load average at start: {info.get('load_average')}   kernel warm-up/compile: {compile_s:.1f} s",
             f"memory bandwidth (numpy copy, read+write): {bandwidth:.1f} GB/s", ""]
    head = f"{'section':9} {'what':30} {'agent-steps/s':>14} {'us/call':>10} {'cpu us':>9} " \
           f"{'B/agent-step':>12} {'GB/s':>6} {'%bw':>5}  parameters"
    lines += [head, "-" * len(head)]
    for r in rows:
        if "ratio" in r.extra:
            continue  # printed under the comparisons
        if r.bytes_per_agent_step is not None and np.isfinite(r.rate):
            gbs = r.bytes_per_agent_step * r.rate / 1e9
            bw = f"{gbs:6.2f} {100 * gbs / bandwidth:5.1f}"
            bpa = f"{r.bytes_per_agent_step:12.0f}"
        else:
            bw, bpa = f"{'-':>6} {'-':>5}", f"{'-':>12}"
        us = f"{r.step_s * 1e6:10.1f}" if np.isfinite(r.step_s) else f"{'-':>10}"
        us += f" {r.cpu_s * 1e6:9.1f}" if np.isfinite(r.cpu_s) else f" {'-':>9}"
        extra = ""
        if "cost_per_10x_edges" in r.extra:
            extra = f"  [x{r.extra['time_ratio']:.2f} time for x{r.extra['edge_ratio']:.2f} edges]"
        if r.extra.get("test_return") is not None:
            extra = f"  [test return {r.extra['test_return']:.4g}]"
        note = f"  ({r.note})" if r.note else ""
        lines.append(f"{r.section:9} {r.name[:30]:30} {_fmt_rate(r.rate):>14} {us} {bpa} {bw}  "
                     f"{_params(r.params)}{extra}{note}")
    ratios = []
    for r in rows:
        if r.name == "SharedPolicyVecEnv" and r.params.get("scenario") == "paper-a":
            ss = next((s for s in rows if s.name.startswith("supersuit")
                       and s.params.get("B") == r.params["B"] and np.isfinite(s.rate)), None)
            if ss:
                ratios.append(f"SB3 adapter / SuperSuit at B={r.params['B']}: {r.rate / ss.rate:.1f}x wall, "
                              f"{ss.cpu_s / r.cpu_s:.1f}x CPU time")
    ours = next((r for r in rows if r.section == "parallel" and r.params.get("n") == 3), None)
    mpe = next((r for r in rows if r.name.startswith("mpe2") and np.isfinite(r.rate)), None)
    if ours and mpe:
        ratios.insert(0, f"parallel env n=3 / MPE2 {mpe.name.split()[-1]} (per agent-step): "
                         f"{ours.rate / mpe.rate:.1f}x wall, {mpe.cpu_s / ours.cpu_s:.1f}x CPU time")
    for r in rows:
        if r.section == "training" and "ratio" in r.extra:
            value = f"{r.extra['ratio']:+.4g}" if " - " in r.name else f"{r.extra['ratio']:.3g}x"
            ratios.append(f"training {r.name}: {value} ({r.note})")
    if ratios:
        lines += ["", "Comparisons (same run):"] + [f"  {s}" for s in ratios]
    skipped = [f"  {r.name}: {r.note}" for r in rows if r.note.startswith("skipped")]
    if skipped:
        lines += ["", "Not measured:", *skipped]
    if goals is None:
        return "\n".join(lines)
    lines += ["", "Targets: the levels consensus_env is measured against"]
    for t in goals:
        v = t["value"]
        val = _fmt_target(v, t["unit"])
        cmp = "<=" if t.get("lower_is_better") else ">="
        th = t["threshold"]
        th = f"{th:.3g}/s" if t["unit"] == "/s" else f"{th:+g}" if t["unit"] == "return" else f"{th:g}x"
        cpu = f", {t['value_cpu']:.2f}x by CPU time" if np.isfinite(t.get("value_cpu", float("nan"))) else ""
        lines.append(f"  [{t['status']:>6}] {t['target']}: {val}{cpu} (target {cmp} {th})")
    return "\n".join(lines)


#: The sections in the order they run (B = 1 sections first: they never start numba's or
#: torch's thread pool, as in real single-env use). A section takes the :class:`Bench` and returns
#: its rows; adding one is a function and an entry here (and in :data:`BENCH_SECTIONS`).
SECTIONS: dict[str, Callable[[Bench], list[Row]]] = {
    "parallel": bench_parallel,
    "sb3": bench_sb3,
    "vector": bench_vector,
    "core": bench_core,
    "adaptive": bench_adaptive,
    "torch": bench_torch,
    "training": bench_training,
}
assert tuple(SECTIONS) == BENCH_SECTIONS


def budget_s(args: BenchArgs) -> float:
    """The time budget per figure: ``--seconds``, else 0.05 s (smoke), 0.3 s (quick), 1.5 s."""
    return args.seconds if args.seconds is not None else 0.05 if args.smoke else 0.3 if args.quick else 1.5


def run(args: BenchArgs) -> dict[str, Any]:
    """Run the selected sections; prints the table and returns the JSON-able result."""
    bench = Bench(cfg=sizes(args), budget=budget_s(args), repeats=args.repeats, compare=args.compare,
                  seed=args.seed, training_repeats=args.training_repeats)
    info = machine_info()
    bench.compile_s = warm_up()
    bandwidth = bandwidth_probe(bench.cfg["bandwidth_mb"])
    rows: list[Row] = []
    t0 = time.perf_counter()
    for section in args.sections:
        rows += SECTIONS[section](bench)
    info["gpu"] = next((r.extra["gpu"] for r in rows if r.extra.get("gpu")), None)
    goals = targets(rows, bandwidth)
    print(report(rows, bandwidth, info, bench.compile_s, goals if args.targets else None))
    print(f"\n(measured in {time.perf_counter() - t0:.1f} s; best of {args.repeats} runs of "
          f"~{bench.budget / args.repeats:.2f} s per figure)")
    return {"machine": info, "compile_s": bench.compile_s, "bandwidth_GBps": bandwidth,
            "args": {**asdict(args), "sections": list(args.sections)}, "budget_s": bench.budget,
            "rows": [{**asdict(r), "rate": _finite(r.rate), "step_s": _finite(r.step_s),
                      "cpu_s": _finite(r.cpu_s)} for r in rows],
            "targets": [{**t, "value": _finite(t["value"]),
                         **({"value_cpu": _finite(t["value_cpu"])} if "value_cpu" in t else {})}
                        for t in goals]}


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: 0, or 1 when a comparison asked for with ``--compare`` could not run
    (its row says why); 2 on bad input, 130 on Ctrl-C (:mod:`training.cli`)."""
    def body(args: BenchArgs) -> int:
        if args.json:  # before measuring: an unwritable path fails now, not after minutes
            check_writable(args.json, "--json", probe_bytes=PROBE_BYTES)
        result = run(args)
        if args.json:
            write_text(args.json, json.dumps(result, indent=2) + "\n", what="--json")
        missing = [r for r in result["rows"] if r["note"].startswith("skipped") and (
            r["section"] == "training" or (r["section"] in ("parallel", "sb3")
                                           and r["name"].startswith(("mpe2", "supersuit"))))]
        if args.compare is True and missing:
            for r in missing:
                print(f"{PROG}: error: --compare: {r['name']} {r['note']}", file=sys.stderr)
            return 1
        return 0

    description = (__doc__ or "").splitlines()[0].replace("``", "")
    return cli.main(PROG, BenchArgs, body, argv, description=description)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
