"""Time to score: wall-clock and agent-steps from a fresh start until validation ``S >= 0.8``.

``python -m training.perf.time_to_score`` (:class:`TimeToScoreArgs`) trains each learner on a
benchmark task (default ``Ring10-v1``) from a fresh start and scores the current policy's
``S = (J_zero - J) / (J_zero - J_adaptive-tuned)`` on the first 32 validation seeds every
``--every`` agent-steps (:class:`training.native.score.TaskScorer`: the references run once),
until ``S >= --target`` or ``--cap`` agent-steps. Learners:

* ``sb3-ppo``: SB3 PPO as :mod:`training.task_runs` ships it (``consensus-benchmark run``'s
  learner: its settings, ``num_envs``, training seeds), trained in slices of ``--every``
  agent-steps (``learn(..., reset_num_timesteps=False)``) and scored between them;
* ``native-ppo``: the native learner with its defaults (:mod:`training.native`), scored at
  the first iteration end past each multiple of ``--every``.

The table gives, per learner, whether the target was reached, the agent-steps and the training
wall-clock to the first score at or above it (evaluations excluded; their time is shown apart),
and the ratio of the wall-clocks. One process, one torch thread by default; nothing asserts a time.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from consensus_env.benchmark import Task, get_task
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy
from training import cli
from training.args import check_finite, check_seed, option, parse
from training.export import from_sb3
from training.files import PROBE_BYTES, check_writable, write_json
from training.native.score import TaskScorer
from training.sb3_policy import ObsLayout
from training.task_runs import make_learner, num_envs, train_seed_base

PROG = "python -m training.perf.time_to_score"
LEARNERS: tuple[str, ...] = ("sb3-ppo", "native-ppo")


@dataclass
class TimeToScoreArgs:
    """Wall-clock and agent-steps until validation S reaches a target, SB3 PPO against the native learner."""

    task: str = option("benchmark task id", "Ring10-v1")
    target: float = option("validation S to reach", 0.8)
    every: int = option("agent-steps between evaluations", 50_000)
    cap: int = option("agent-steps at most per learner", 2_000_000)
    validation_seeds: int = option("validation seeds S is scored on", 32)
    learners: list[str] = option("learners to run", factory=lambda: list(LEARNERS), nargs="+",
                                 choices=LEARNERS, metavar="NAME")
    seed: int = option("training seed", 0)
    threads: int = option("torch intra-op threads", 1)
    json: str | None = option("also write the results as JSON", None, metavar="PATH")

    def validate(self) -> None:
        check_finite("--target", self.target)
        for name in ("every", "cap", "validation_seeds", "threads"):
            value = getattr(self, name)
            if value < 1:
                raise InvalidParameterError(f"--{name.replace('_', '-')}: must be >= 1, got {value}")
        check_seed("--seed", self.seed)


@dataclass
class Reached:
    """One learner's run: ``curve`` of ``(agent_steps, wall_s, cpu_s, S)``; ``agent_steps``,
    ``wall_s`` and ``cpu_s`` (training only) at the first ``S >= target`` (``None`` if never),
    ``total_*`` at the end, ``eval_s`` the evaluations' wall-clock."""

    learner: str
    curve: list[dict[str, float]]
    agent_steps: int | None
    wall_s: float | None
    cpu_s: float | None
    total_agent_steps: int
    total_wall_s: float
    total_cpu_s: float
    eval_s: float


def _first(curve: list[dict[str, float]], target: float) -> dict[str, float] | None:
    return next((p for p in curve if p["value"] >= target), None)


def _result(learner: str, curve: list[dict[str, float]], target: float, steps: int, wall: float, cpu: float,
            eval_s: float) -> Reached:
    hit = _first(curve, target)
    if hit is None:
        return Reached(learner, curve, None, None, None, steps, wall, cpu, eval_s)
    return Reached(learner, curve, int(hit["agent_steps"]), float(hit["wall_s"]), float(hit["cpu_s"]), steps,
                   wall, cpu, eval_s)


def run_sb3(task: Task, args: TimeToScoreArgs, scorer: TaskScorer) -> Reached:
    """SB3 PPO as :func:`training.task_runs.train_on_task` builds it, scored every ``--every`` steps."""
    import torch

    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

    torch.set_num_threads(args.threads)
    venv = SharedPolicyVecEnv(num_envs=num_envs(task), **task.make_env_kwargs("learner"))
    venv.seed(train_seed_base(task, args.seed))
    model = make_learner("ppo", venv, args.seed)
    b = venv.observation_builder
    observation = ObsLayout(max_degree=b.max_degree, prev_action=b.prev_action, time_feature=b.time_feature,
                            n_agents=task.n_agents).observation(scale_free=True, action_gain=task.action_gain)
    curve: list[dict[str, float]] = []
    wall = cpu = eval_s = 0.0
    while int(model.num_timesteps) < args.cap:
        t0, c0 = time.perf_counter(), time.process_time()
        model.learn(total_timesteps=args.every, reset_num_timesteps=False, progress_bar=False)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        t0 = time.perf_counter()
        policy = SavedPolicy(*from_sb3(model, observation=observation, task=task))  # (train_on_task's)
        value = scorer(policy)
        eval_s += time.perf_counter() - t0
        curve.append({"agent_steps": int(model.num_timesteps), "wall_s": wall, "cpu_s": cpu,
                      "value": value})
        if value >= args.target:
            break
    venv.close()
    return _result("sb3-ppo", curve, args.target, int(model.num_timesteps), wall, cpu, eval_s)


def run_native(task: Task, args: TimeToScoreArgs, scorer: TaskScorer) -> Reached:
    """The native learner (its defaults), scored past every multiple of ``--every`` steps."""
    from training.native.trainer import train_policy

    points = range(args.every, args.cap + 1, args.every)
    _, s = train_policy(task, seed=args.seed, agent_steps=args.cap, curve_points=points, evaluate=scorer,
                        target=args.target, threads=args.threads)
    return _result("native-ppo", s["curve"], args.target, s["agent_steps"], s["wall_s"], s["cpu_s"],
                   s["eval_s"])


def measure(args: TimeToScoreArgs, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every learner of ``args``; JSON-ready."""
    task = get_task(args.task)
    scorer = TaskScorer(task, count=args.validation_seeds)
    runs = {"sb3-ppo": run_sb3, "native-ppo": run_native}
    results = []
    for name in args.learners:
        if progress is not None:
            progress(name)
        results.append(asdict(runs[name](task, args, scorer)))
    return {"args": asdict(args), "results": results}


def format_report(report: dict[str, Any]) -> str:
    """The table of :func:`measure`'s report."""
    a = report["args"]
    lines = [f"time to validation S >= {a['target']:g} on {a['task']} ({a['validation_seeds']} validation "
             f"seeds, scored every {a['every']:,} agent-steps, cap {a['cap']:,}; seed {a['seed']}, "
             f"{a['threads']} torch thread(s))",
             f"{'learner':<11} {'reached':>7} {'agent-steps':>12} {'wall-clock s':>12} {'CPU s':>9} "
             f"{'agent-steps/s':>13} {'final S':>8} {'eval s':>7}"]
    hits = {}
    for r in report["results"]:
        rate = r["total_agent_steps"] / r["total_wall_s"] if r["total_wall_s"] > 0 else float("nan")
        final = r["curve"][-1]["value"] if r["curve"] else float("nan")
        reached = r["agent_steps"] is not None
        more = "" if reached else "> "
        steps = r["agent_steps"] if reached else r["total_agent_steps"]
        wall = r["wall_s"] if reached else r["total_wall_s"]
        cpu = r["cpu_s"] if reached else r["total_cpu_s"]
        lines.append(f"{r['learner']:<11} {'yes' if reached else 'no':>7} {more + f'{steps:,}':>12} "
                     f"{more + f'{wall:.1f}':>12} {more + f'{cpu:.1f}':>9} {rate:>13,.0f} {final:>8.3f} "
                     f"{r['eval_s']:>7.1f}")
        if reached:
            hits[r["learner"]] = r
    if "sb3-ppo" in hits and "native-ppo" in hits and hits["native-ppo"]["wall_s"] > 0:
        sb3, nat = hits["sb3-ppo"], hits["native-ppo"]
        lines.append(f"to the target, sb3-ppo / native-ppo: wall-clock {sb3['wall_s'] / nat['wall_s']:.1f}x, "
                     f"CPU {sb3['cpu_s'] / max(nat['cpu_s'], 1e-9):.1f}x, agent-steps "
                     f"{sb3['agent_steps'] / nat['agent_steps']:.2f}x")
    lines.append("wall-clock and CPU: training only, from the fresh start to the first evaluation at or "
                 "above the target (the evaluations' own wall-clock is 'eval s')")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: 0; 2 on bad input, 130 on Ctrl-C (:mod:`training.cli`)."""
    args = parse(TimeToScoreArgs, argv, PROG, (__doc__ or "").splitlines()[0])

    def body() -> int:
        args.validate()
        get_task(args.task)  # an unknown task fails now
        if args.json:
            check_writable(args.json, "--json", probe_bytes=PROBE_BYTES)
        report = measure(args, progress=lambda s: print(f"training {s} ...", flush=True))
        print(format_report(report))
        if args.json:
            write_json(args.json, report, what="--json")
        return 0

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
