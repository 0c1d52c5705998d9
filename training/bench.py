"""``consensus-bench``: agent-steps per second of every hot path, the alternatives in the same run.

One agent-step is one agent advanced by one ``dt`` (a step of ``B`` environments of ``n`` agents
is ``B n`` agent-steps). Every figure is the best of ``--repeats`` timed runs of about
``--seconds / --repeats`` each, after a warm-up call (which also compiles the numba kernels on a
first run; their compile time is printed). Sections:

* ``parallel``: the PettingZoo parallel env (dict API, random actions, reset when an episode
  ends) at ``n = 3`` and ``30``; MPE2's ``simple_spread_v3`` (``N = 3``, the same loop) when
  ``mpe2`` is installed, and the ratio per agent-step.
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
* ``torch``: :class:`~consensus_env.torch_backend.TorchConsensusCore` on the CPU, and on the
  GPU when torch sees one.

A memory-bandwidth probe (a large numpy copy, bytes read + written per second) and, per row,
the bytes each agent-step must at least move (model in :func:`core_bytes`, :func:`env_bytes`)
give the distance to the machine's limit. ``--quick`` runs in under a minute; ``--smoke`` uses
tiny sizes (for tests). ``--json PATH`` writes everything. No figure is asserted anywhere.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import itertools
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from consensus_env.backends import numba as kernels

# B = 1 sections first: they never start numba's (or torch's) thread pool, as in real single-env use
SECTIONS = ("parallel", "sb3", "vector", "core", "adaptive", "torch")

TARGETS = {
    "parallel_vs_mpe2": 10.0,  # ours / MPE2 simple_spread_v3 per agent-step, n = 3
    "vector_rk4_tv_rate": 13e6,  # agent-steps/s, B = 1024, n = 100, time-varying, RK4
    "sb3_vs_supersuit": 10.0,  # SharedPolicyVecEnv / SuperSuit path, same B
    "core_cost_per_10x_edges": 12.0,  # time ratio for 10x edges, 1e3 -> 1e5 agents
}


@dataclass
class BenchArgs:
    """Arguments of ``consensus-bench`` (see :func:`parse_args`)."""

    quick: bool = False
    smoke: bool = False
    json: str | None = None
    seconds: float | None = None
    repeats: int = 3
    sections: tuple[str, ...] = SECTIONS
    compare: bool = True
    seed: int = 0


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


# ---------------------------------------------------------------------------- timing
def _calibrate(fn: Callable[[], Any], share_s: float) -> int:
    """Calls of ``fn`` that take about ``share_s`` seconds (after one warm-up call)."""
    fn()
    t0 = time.perf_counter()
    calls = 0
    while True:  # calibrate on a tenth of the share, at least one call
        fn()
        calls += 1
        if time.perf_counter() - t0 >= 0.1 * share_s:
            break
    return max(1, int(share_s / ((time.perf_counter() - t0) / calls)))


#: CPU seconds per call of the last :func:`measure` / :func:`measure_pair` (process time, all
#: threads): on a machine shared with other jobs it is the steadier figure for serial code.
LAST_CPU: list[float] = []


def _timed(fn: Callable[[], Any], calls: int) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - t0) / calls, (time.process_time() - c0) / calls


def cycling(step: Callable[[Any], Any], inputs: Iterable[Any]) -> Callable[[], None]:
    """``step(a)`` on the next of ``inputs`` (cycled), for :func:`measure`: the harness costs one
    ``next()`` per call, so the figures of fast candidates are not its overhead."""
    nxt = itertools.cycle(list(inputs)).__next__

    def call() -> None:
        step(nxt())

    return call


#: Calls of :func:`bounded_stepper` between restores of the initial state. Under ``u = 0`` the
#: uncontrolled plant grows (the paper's point): the core section's rows leave the divergence bound
#: after 900-1400 steps, and a diverged row is frozen, after which every step would time the guard
#: (numpy ``clip``/``where``) instead of the step. In 50 steps (``t = 0.5``) ``max |x|`` grows at
#: most ~2x from ``max |x0| = 1`` on those scenarios.
RESTORE_EVERY = 50


def bounded_stepper(core: Any, u: Any, after: Callable[[], Any] | None = None) -> Callable[[], None]:
    """``core.step(u)`` (then ``after()``), the core's initial ``x, r, t`` put back every
    :data:`RESTORE_EVERY` calls, so that the timed steps stay in the normal regime (no row diverged).
    The saved arrays stay valid: a step replaces the core's state arrays, it never writes them."""
    x0, r0, t0 = core.x, core.r, core.t
    restore = itertools.cycle([False] * (RESTORE_EVERY - 1) + [True]).__next__

    def step() -> None:
        core.step(u)
        if after is not None:
            after()
        if restore():
            core.x, core.r, core.t = x0, r0, t0

    return step


def diverged_note(core: Any) -> str:
    """A row's note when some row of ``core`` diverged while being timed (then the figure is not
    the step's): empty otherwise. Works for the numpy and the torch core."""
    if bool(core.diverged.any()):
        return "a row diverged while timed: the figure includes the guard path"
    return ""


def measure(fn: Callable[[], Any], agents: int, budget_s: float, repeats: int) -> tuple[float, float]:
    """Best-of-``repeats`` wall seconds per call of ``fn`` (each repeat ~``budget_s / repeats``),
    after one warm-up call; returns ``(agent-steps/s, seconds per call)`` (CPU time in :data:`LAST_CPU`)."""
    calls = _calibrate(fn, budget_s / repeats)
    runs = [_timed(fn, calls) for _ in range(repeats)]
    LAST_CPU[:] = [min(c for _, c in runs)]
    best = min(w for w, _ in runs)
    return agents / best, best


def measure_group(fns: Sequence[tuple[Callable[[], Any], int]], budget_s: float, repeats: int
                  ) -> list[tuple[float, float]]:
    """:func:`measure` of several candidates ``(fn, agents)``, their repeats interleaved
    (a, b, c, a, b, c, ...) so that a change of the machine's load during the run hits all alike:
    for the ratios. CPU seconds per call land in :data:`LAST_CPU`, in order."""
    calls = [_calibrate(fn, budget_s / repeats) for fn, _ in fns]
    runs: list[list[tuple[float, float]]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, (fn, _) in enumerate(fns):
            runs[k].append(_timed(fn, calls[k]))
    LAST_CPU[:] = [min(c for _, c in rk) for rk in runs]
    out = []
    for (_, agents), rk in zip(fns, runs, strict=True):
        best = min(w for w, _ in rk)
        out.append((agents / best, best))
    return out


def measure_pair(fa: Callable[[], Any], agents_a: int, fb: Callable[[], Any], agents_b: int, budget_s: float,
                 repeats: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """:func:`measure_group` of two candidates."""
    a, b = measure_group([(fa, agents_a), (fb, agents_b)], budget_s, repeats)
    return a, b


def bandwidth_probe(megabytes: int, repeats: int = 5) -> float:
    """Memory bandwidth in GB/s from a large ``np.copyto``: (bytes read + bytes written) / time."""
    n = megabytes * 2**20 // 8
    src = np.ones(n)
    dst = np.empty_like(src)
    np.copyto(dst, src)  # fault the pages in
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2 * src.nbytes / best / 1e9


@contextlib.contextmanager
def numpy_fallback() -> Iterator[None]:
    """Run the block as if numba were absent: cores built inside take the numpy path, and the
    observation builder its numpy code."""
    saved = kernels.AVAILABLE
    kernels.AVAILABLE = False
    try:
        yield
    finally:
        kernels.AVAILABLE = saved


# ---------------------------------------------------------------------------- traffic model
def core_bytes(n: int, e: int, *, method: str, modes: int, itemsize: int, batch: int) -> float:
    """Bytes one agent-step of the core must at least read + write: the row's state ``x, r, u`` in
    and ``x, r`` out, ``t``, its coefficients (``alpha, beta``, plus ``cos, sin`` of the phases and
    weights when time-varying; ``Phi, Gamma`` for ``exact``), and the graph arrays shared by all
    rows (``indptr, col`` int64, ``xi``) once per step."""
    s = itemsize
    if method == "exact":
        row = 2 * n * n * s + 5 * n * s + 16
        shared = n * n * s
    else:
        row = 5 * n * s + 16 + (n + e) * s + (2 * (n + e) * modes * s + modes * (8 + s))
        shared = 8 * (n + 1) + 8 * e + e * s + n * s
    return (row + shared / batch) / n


def env_bytes(n: int, obs_size: int) -> float:
    """Bytes per agent-step an env adds to the core's: the action in (float64), the observation
    out (float32), the clipped state copies and the reward (float64)."""
    return 8 + 4 * obs_size + 16 + 8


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


def bench_parallel(cfg: dict[str, Any], budget: float, repeats: int, compare: bool, seed: int) -> list[Row]:
    import consensus_env as ce

    rows = []
    mpe_env: Any = None
    if compare:
        try:
            from mpe2 import simple_spread_v3
        except ImportError:
            rows.append(Row("parallel", "mpe2 simple_spread_v3", {"n": 3}, float("nan"), float("nan"), 3,
                            note="skipped: mpe2 not installed (pip install consensus_env[bench])"))
        else:
            mpe_env = simple_spread_v3.parallel_env(N=3, max_cycles=1000)
    for n in cfg["parallel_n"]:
        env = ce.parallel_env("paper-a") if n == 3 else ce.parallel_env("constant", n_agents=n)
        if n == 3 and mpe_env is not None:
            (rate, sec), (mrate, msec) = measure_pair(_parallel_stepper(env, seed), n,
                                                      _parallel_stepper(mpe_env, seed), 3, budget, repeats)
            cpu = LAST_CPU[0]
            rows.append(Row("parallel", "mpe2 simple_spread_v3", {"n": 3, "max_cycles": 1000,
                            "actions": "discrete (default)"}, mrate, msec, 3, note="interleaved with n=3",
                            cpu_s=LAST_CPU[1]))
        else:
            rate, sec = measure(_parallel_stepper(env, seed), n, budget, repeats)
            cpu = LAST_CPU[0]
        eng = env._engine
        b = core_bytes(n, eng.scenario.graph.num_directed_edges, method=eng.core.method, modes=0,
                       itemsize=8, batch=1) + env_bytes(n, eng.obs_size)
        scen = "paper-a" if n == 3 else f"constant ring n={n}"
        rows.insert(len(rows) - (1 if n == 3 and mpe_env is not None else 0),
                    Row("parallel", "consensus_v0.parallel_env", {"n": n, "scenario": scen,
                        "method": eng.core.method, "backend": eng.core.backend}, rate, sec, n, b, cpu_s=cpu))
    return rows


def bench_vector(cfg: dict[str, Any], budget: float, repeats: int, seed: int) -> list[Row]:
    from consensus_env.envs.vector_env import ConsensusVectorEnv
    from consensus_env.scenarios import make_scenario

    rows = []
    configs = [(v, b, n, "auto") for v in ("constant", "time-varying")
               for b in cfg["batch"] for n in cfg["n"]]
    big_b, big_n = max(cfg["batch"]), max(cfg["n"])
    configs.append(("time-varying", big_b, big_n, "numpy"))
    for variation, b, n, backend in configs:
        with numpy_fallback() if backend == "numpy" else contextlib.nullcontext():
            sc = make_scenario(variation, n_agents=n)
            env = ConsensusVectorEnv(b, sc)
            env.reset(seed=seed)
            step = cycling(env.step, np.random.default_rng(seed).uniform(-1, 1, (8, b, n)))
            rate, sec = measure(step, b * n, budget, repeats)
        cpu = LAST_CPU[0]
        core = env.core
        modes = core.coeffs.num_modes
        by = core_bytes(n, sc.graph.num_directed_edges, method=core.method, modes=modes, itemsize=8,
                        batch=b) + env_bytes(n, env._engine.obs_size)
        rows.append(Row("vector", "ConsensusVectorEnv", {"B": b, "n": n, "coefficients": variation,
                        "graph": "ring", "method": core.method, "backend": core.backend}, rate, sec,
                        b * n, by, note="numpy fallback" if backend == "numpy" else "", cpu_s=cpu))
        env.close()
    return rows


def bench_sb3(cfg: dict[str, Any], budget: float, repeats: int, compare: bool, seed: int) -> list[Row]:
    import consensus_env as ce
    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    try:
        import supersuit as ss
    except ImportError:
        ss = None
    rows = []
    n = 3
    for b in cfg["sb3_batch"]:
        acts = np.random.default_rng(seed).uniform(-1, 1, (8, b * n, 1)).astype(np.float32)
        venv = SharedPolicyVecEnv(b, "paper-a")
        venv.seed(seed)
        venv.reset()
        step = cycling(venv.step, acts)
        eng = venv._engine
        by = core_bytes(n, 4, method=eng.core.method, modes=0, itemsize=8, batch=b)
        by += env_bytes(n, eng.obs_size)
        if not compare or ss is None:
            rate, sec = measure(step, b * n, budget, repeats)
            rows.append(Row("sb3", "SharedPolicyVecEnv", {"B": b, "n": n, "scenario": "paper-a"}, rate, sec,
                            b * n, by, cpu_s=LAST_CPU[0]))
            if compare:
                rows.append(Row("sb3", "supersuit concat_vec_envs_v1", {"B": b, "n": n}, float("nan"),
                                float("nan"), b * n, note="skipped: supersuit not installed "
                                "(pip install consensus_env[bench])"))
            continue
        sv = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(ce.parallel_env("paper-a")), b,
                                   num_cpus=0, base_class="stable_baselines3")
        sv.reset()  # (its seed() does not reach the PettingZoo env: see wrappers/sb3.py)
        sstep = cycling(sv.step, acts)

        (rate, sec), (srate, ssec) = measure_pair(step, b * n, sstep, b * n, budget, repeats)
        rows.append(Row("sb3", "SharedPolicyVecEnv", {"B": b, "n": n, "scenario": "paper-a"}, rate, sec,
                        b * n, by, cpu_s=LAST_CPU[0]))
        rows.append(Row("sb3", "supersuit concat_vec_envs_v1", {"B": b, "n": n, "scenario": "paper-a",
                        "num_cpus": 0}, srate, ssec, b * n, note="interleaved with the adapter",
                        cpu_s=LAST_CPU[1]))
        sv.close()
    from consensus_env.scenarios import make_scenario

    for variation in ("constant", "time-varying"):  # the adapter alone, on the vector env's grid
        for b in cfg["sb3_batch"]:
            for n in cfg["n"]:
                sc = make_scenario(variation, n_agents=n)
                venv = SharedPolicyVecEnv(b, sc)
                venv.seed(seed)
                venv.reset()
                acts = np.random.default_rng(seed).uniform(-1, 1, (8, b * n, 1)).astype(np.float32)
                rate, sec = measure(cycling(venv.step, acts), b * n, budget, repeats)
                eng = venv._engine
                by = core_bytes(n, sc.graph.num_directed_edges, method=eng.core.method,
                                modes=eng.core.coeffs.num_modes, itemsize=8, batch=b)
                by += env_bytes(n, eng.obs_size)
                rows.append(Row("sb3", "SharedPolicyVecEnv", {"B": b, "n": n, "coefficients": variation,
                                "graph": "ring", "method": eng.core.method}, rate, sec, b * n, by,
                                cpu_s=LAST_CPU[0]))
                venv.close()
    return rows


#: The core section's graphs: Watts-Strogatz small-world (degree 4, 10% of the edges rewired to
#: random far agents: the targets) and its ring lattice (p = 0, every neighbour within 2 places),
#: which separates the cost of the edges from that of random memory access.
CORE_GRAPHS = {"small-world k=4 p=0.1": 0.1, "ring lattice k=4 (p=0)": 0.0}


def _core(n: int, seed: int, backend: str, batch: int = 1, p: float = 0.1) -> tuple[Any, Any]:
    from consensus_env.core import ConsensusCore
    from consensus_env.scenarios import make_scenario

    sc = make_scenario("constant", graph="small-world", n_agents=n, graph_params={"k": 4, "p": p},
                       graph_seed=seed)
    core = ConsensusCore(sc.graph, batch_size=batch, dt=0.01, xi=sc.xi_array(), backend=backend,
                         divergence_bound=sc.divergence_bound)
    rng = np.random.default_rng(seed)
    draws = [sc.sample(rng) for _ in range(batch)]
    core.reset_rows(np.arange(batch), np.stack([d[0] for d in draws]), [d[1] for d in draws])
    return sc, core


def bench_core(cfg: dict[str, Any], budget: float, repeats: int, seed: int) -> list[Row]:
    rows = []
    backends = ["numba", "numpy"] if kernels.AVAILABLE else ["numpy"]
    for backend, (graph, p) in [(b, g) for b in backends for g in CORE_GRAPHS.items()]:
        if p != 0.1 and backend != backends[0]:
            continue  # the lattice for the default backend only
        cores = [_core(n, seed, backend, p=p) for n in cfg["core_n"]]
        steppers = [(bounded_stepper(core, np.zeros((1, sc.n_agents))), sc.n_agents) for sc, core in cores]
        results = measure_group(steppers, budget, repeats)  # sizes interleaved: fair ratios
        cpus = list(LAST_CPU)
        prev: tuple[float, float, int] | None = None
        for (sc, core), (rate, sec), cpu in zip(cores, results, cpus, strict=True):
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


def bench_adaptive(cfg: dict[str, Any], budget: float, repeats: int, seed: int) -> list[Row]:
    from baselines.adaptive import AdaptiveController
    from consensus_env.envs.vector_env import ConsensusVectorEnv
    from consensus_env.scenarios import make_scenario

    rows = []
    sizes = [(b, n, "auto") for b in cfg["batch"] for n in cfg["n"]]
    sizes += [(min(cfg["batch"]), min(cfg["n"]), "numpy"), (max(cfg["batch"]), max(cfg["n"]), "numpy")]
    for b, n, backend in sizes:
        env = ConsensusVectorEnv(b, make_scenario("time-varying", n_agents=n))
        env.reset(seed=seed)
        obs = env._engine.observe().reshape(b * n, -1)
        ctrl = AdaptiveController(env, backend=backend)
        ctrl.reset()

        def predict(ctrl: Any = ctrl, obs: Any = obs) -> None:
            ctrl.predict(obs)

        rate, sec = measure(predict, b * n, budget, repeats)
        d = env._engine.observation_builder.max_degree
        # obs in (float32), the estimates in and out, the action; the numpy path's float64 copy
        by = 4 * obs.shape[1] + 2 * 8 * (1 + d) + 8 + (8 * obs.shape[1] if ctrl.backend == "numpy" else 0)
        rows.append(Row("adaptive", "AdaptiveController.predict", {"B": b, "n": n, "graph": "ring",
                        "backend": ctrl.backend}, rate, sec, b * n, float(by),
                        note="the numpy reference" if backend == "numpy" else "", cpu_s=LAST_CPU[0]))
        env.close()
    return rows


info_gpu: list[str | None] = [None]  # the GPU the torch section saw (for the report's header)


def bench_torch(cfg: dict[str, Any], budget: float, repeats: int, seed: int) -> list[Row]:
    try:
        import torch

        from consensus_env.torch_backend import TorchConsensusCore
    except ImportError:
        return [Row("torch", "TorchConsensusCore", {}, float("nan"), float("nan"), 0,
                    note="skipped: torch not installed")]
    from consensus_env.scenarios import make_scenario

    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    if torch.cuda.is_available():
        info_gpu[0] = torch.cuda.get_device_name(0)
    rows = []
    b, n = max(cfg["batch"]), max(cfg["n"])
    sc = make_scenario("time-varying", n_agents=n)
    big_n = max(cfg["core_n"])
    big, _ = _core(big_n, seed, "numpy")
    cases = [("vector-sized batch", sc, b), ("core alone", None, 1)]
    for device in devices:
        for label, scen, batch in cases:
            if scen is None:
                graph, var, amp, nn = big.graph, "constant", 0.0, big_n
            else:
                graph, var, amp, nn = scen.graph, scen.variation, scen.amplitude, n
            core = TorchConsensusCore(graph, batch_size=batch, dt=0.01, variation=var, amplitude=amp,
                                      method="rk4", device=device)
            s = scen if scen is not None else make_scenario("constant", graph=graph)
            rng = np.random.default_rng(seed)
            draws = [s.sample(rng) for _ in range(batch)]
            core.reset_rows(np.arange(batch), np.stack([d[0] for d in draws]), [d[1] for d in draws])
            u = torch.zeros((batch, nn), dtype=torch.float64, device=device)
            step = bounded_stepper(core, u, torch.cuda.synchronize if device == "cuda" else None)
            rate, sec = measure(step, batch * nn, budget, repeats)
            cpu = LAST_CPU[0]
            cpu_only = "no GPU visible: CPU only" if not torch.cuda.is_available() else ""
            rows.append(Row("torch", "TorchConsensusCore.step", {"device": device, "B": batch, "n": nn,
                            "case": label, "coefficients": var, "method": "rk4"}, rate, sec, batch * nn,
                            core_bytes(nn, graph.num_directed_edges, method="rk4",
                                       modes=core.coeffs.num_modes, itemsize=8, batch=batch),
                            note=diverged_note(core) or cpu_only, cpu_s=cpu))
    return rows


# ---------------------------------------------------------------------------- report
def sizes(args: BenchArgs) -> dict[str, Any]:
    if args.smoke:
        return {"parallel_n": [3, 30], "batch": [1, 4], "n": [3, 10], "sb3_batch": [1, 4],
                "core_n": [100, 1000], "bandwidth_mb": 16}
    return {"parallel_n": [3, 30], "batch": [1, 64, 1024], "n": [3, 10, 100],
            "sb3_batch": [1, 64] if args.quick else [1, 64, 1024], "core_n": [1000, 10000, 100000],
            "bandwidth_mb": 128 if args.quick else 512}


def warm_up(batches: tuple[int, ...] = (1,)) -> float:
    """Compile (or load from numba's cache) the kernels for these batch sizes (``1``: the serial
    ones; ``4096``: the parallel ones, which start numba's thread pool); returns the seconds."""
    if not kernels.AVAILABLE:
        return 0.0
    from consensus_env.core import ConsensusCore
    from consensus_env.graphs import make_graph
    from consensus_env.observations import LocalObservation
    from consensus_env.scenarios import make_scenario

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
        kernels.consensus_metrics(np.zeros((2 * b, 5)), np.zeros((2 * b, 5)), np.zeros((2 * b, 1)))
        kernels.clip_states(np.zeros((2 * b, 5)), np.zeros((2 * b, 5)), 1.0)
        kernels.local_reward(np.zeros((2 * b, 5)), np.zeros((2 * b, 5)), np.zeros((2 * b, 5)), 0.01)
    from consensus_env.envs.batched import BatchedConsensusEnv

    for name in ("paper-a", "time-varying"):  # the fused environment steps (exact, RK4)
        for b in batches:
            for agent_rows in (False, True):  # (True: the SB3 adapter's layout)
                eng = BatchedConsensusEnv(name, batch_size=b, agent_rows=agent_rows,
                                          reward_dtype=np.float32 if agent_rows else np.float64)
                eng.reset_rows(np.arange(b))
                for dtype in (np.float64, np.float32):  # (SB3 hands the adapter float32 actions)
                    eng.step_observe(np.zeros((b * eng.n, 1) if agent_rows else (b, eng.n), dtype))
    from baselines.adaptive import AdaptiveController
    from baselines.base import make_context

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
    """The issue's targets, each with its measured value, the threshold and met / missed / n.a."""
    out: list[dict[str, Any]] = []

    def find(section: str, name: str, **params: Any) -> Row | None:
        for r in rows:
            if (r.section == section and r.name == name
                    and all(r.params.get(k) == v for k, v in params.items())
                    and not r.note.startswith("skipped") and r.note != "numpy fallback"):
                return r
        return None

    ours, mpe = find("parallel", "consensus_v0.parallel_env", n=3), find("parallel", "mpe2 simple_spread_v3")
    ratio = ours.rate / mpe.rate if ours and mpe else float("nan")
    out.append({"target": "parallel env n=3 vs MPE2 simple_spread_v3 (per agent-step)", "value": ratio,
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
    for t in out:
        v, th = t["value"], t["threshold"]
        if not np.isfinite(v) or not t.get("applies", True):
            t["status"] = "n/a"
        elif t.get("info"):
            t["status"] = "info"
        else:
            t["status"] = "met" if (v <= th if t.get("lower_is_better") else v >= th) else "MISSED"
    return out


def report(rows: list[Row], bandwidth: float, info: dict[str, Any], compile_s: float,
           goals: list[dict[str, Any]]) -> str:
    lines = [f"consensus-bench  cpu: {info['cpu']} ({info['cores']} cores, {info['threads']} numba threads)  "
             f"numpy {info['numpy']}  numba {info['numba']}  torch {info.get('torch')}  "
             f"gpu: {info.get('gpu') or 'none'}",
             f"load average at start: {info.get('load_average')}   kernel warm-up/compile: {compile_s:.1f} s",
             f"memory bandwidth (numpy copy, read+write): {bandwidth:.1f} GB/s", ""]
    head = f"{'section':9} {'what':30} {'agent-steps/s':>14} {'us/call':>10} {'cpu us':>9} " \
           f"{'B/agent-step':>12} {'GB/s':>6} {'%bw':>5}  parameters"
    lines += [head, "-" * len(head)]
    for r in rows:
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
        ratios.insert(0, "parallel env n=3 / MPE2 simple_spread_v3 (per agent-step): "
                         f"{ours.rate / mpe.rate:.1f}x wall, {mpe.cpu_s / ours.cpu_s:.1f}x CPU time")
    if ratios:
        lines += ["", "Comparisons (same run):"] + [f"  {s}" for s in ratios]
    lines += ["", "Targets:"]
    for t in goals:
        v = t["value"]
        val = "-" if not np.isfinite(v) else (f"{v:.3g}/s" if t["unit"] == "/s" else f"{v:.2f}x")
        cmp = "<=" if t.get("lower_is_better") else ">="
        th = f"{t['threshold']:.3g}/s" if t["unit"] == "/s" else f"{t['threshold']:g}x"
        cpu = f", {t['value_cpu']:.2f}x by CPU time" if np.isfinite(t.get("value_cpu", float("nan"))) else ""
        lines.append(f"  [{t['status']:>6}] {t['target']}: {val}{cpu} (target {cmp} {th})")
    return "\n".join(lines)


def run(args: BenchArgs) -> dict[str, Any]:
    """Run the selected sections; prints the table and returns the JSON-able result."""
    cfg = sizes(args)
    budget = args.seconds if args.seconds is not None else 0.05 if args.smoke else 0.3 if args.quick else 1.5
    info = machine_info()
    compile_s = warm_up()
    bandwidth = bandwidth_probe(cfg["bandwidth_mb"])
    rows: list[Row] = []
    t0 = time.perf_counter()
    for section in args.sections:
        if section == "parallel":
            rows += bench_parallel(cfg, budget, args.repeats, args.compare, args.seed)
        elif section == "vector":
            compile_s += warm_up((4096,))  # the parallel kernels (excluded from the timings)
            rows += bench_vector(cfg, budget, args.repeats, args.seed)
        elif section == "sb3":
            rows += bench_sb3(cfg, budget, args.repeats, args.compare, args.seed)
        elif section == "core":
            rows += bench_core(cfg, budget, args.repeats, args.seed)
        elif section == "adaptive":
            rows += bench_adaptive(cfg, budget, args.repeats, args.seed)
        elif section == "torch":
            rows += bench_torch(cfg, budget, args.repeats, args.seed)
    info["gpu"] = info_gpu[0]
    goals = targets(rows, bandwidth)
    print(report(rows, bandwidth, info, compile_s, goals))
    print(f"\n(measured in {time.perf_counter() - t0:.1f} s; best of {args.repeats} runs of "
          f"~{budget / args.repeats:.2f} s per figure)")
    result = {"machine": info, "compile_s": compile_s, "bandwidth_GBps": bandwidth,
              "args": {**asdict(args), "sections": list(args.sections)}, "budget_s": budget,
              "rows": [{**asdict(r), "rate": _finite(r.rate), "step_s": _finite(r.step_s),
                        "cpu_s": _finite(r.cpu_s)} for r in rows],
              "targets": [{**t, "value": _finite(t["value"]),
                           **({"value_cpu": _finite(t["value_cpu"])} if "value_cpu" in t else {})}
                          for t in goals]}
    if args.json:
        from training.evaluate import atomic_write_text

        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
    return result


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def parse_args(argv: Sequence[str] | None = None) -> BenchArgs:
    p = argparse.ArgumentParser(prog="consensus-bench",
                                description=__doc__.splitlines()[0] if __doc__ else None)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true",
                      help="short timings, SuperSuit at B=1024 skipped (under a minute)")
    mode.add_argument("--smoke", action="store_true", help="tiny sizes, for tests (seconds)")
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    p.add_argument("--seconds", type=float, help="time budget per figure (default 1.5; quick 0.3)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per figure; the best counts")
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {SECTIONS}")
    p.add_argument("--no-compare", action="store_true", help="skip MPE2 and SuperSuit")
    p.add_argument("--seed", type=int, default=0)
    ns = p.parse_args(argv)
    sections = tuple(s.strip() for s in ns.sections.split(",") if s.strip())
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        p.error(f"--sections: unknown {bad}; choose from {list(SECTIONS)}")
    if ns.repeats < 1:
        p.error("--repeats: must be >= 1")
    if ns.seconds is not None and not ns.seconds > 0:
        p.error("--seconds: must be > 0")
    return BenchArgs(quick=ns.quick, smoke=ns.smoke, json=ns.json, seconds=ns.seconds, repeats=ns.repeats,
                     sections=sections, compare=not ns.no_compare, seed=ns.seed)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point."""
    run(parse_args(argv))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
