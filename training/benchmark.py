"""``consensus-benchmark``: the v1 tasks, the learners' table over training seeds, and its report.

* ``consensus-benchmark list``: the tasks (id, agents, horizon, budget, what makes each hard).
* ``consensus-benchmark run --algos ppo recurrent-ppo sac --seeds 0-4 --tasks all``: trains every
  (task, algorithm, seed) with :func:`training.task_runs.train_on_task` (the task's env, budget
  and training seeds) and scores it on the task's test seeds and the symmetry split. Resumable:
  a run whose ``scores.json`` exists is skipped (an interrupted one starts again). ``--jobs N``
  runs N at once (one torch thread each). ``--tasks`` takes ids, ``all`` or ``beyond-paper``
  (the tasks where the paper's theory does not apply).
* ``consensus-benchmark report``: :mod:`training.benchmark_report` (``docs/results.md``,
  ``results/v1.json`` and the performance-profile figure).

Layout under ``--results DIR`` (default ``results``)::

    runs/<task>/baselines.json             the classical baselines on the test seeds
    runs/<task>/<algo>/seed<k>/policy/     the saved policy (consensus-eval --task T --policy sb3:...)
    runs/<task>/<algo>/seed<k>/final/      the SB3 bundle (trusted: fine-tuning, consensus-export)
    runs/<task>/<algo>/seed<k>/train.json  the training summary (agent-steps, wall time)
    runs/<task>/<algo>/seed<k>/scores.json the run's test scores (schema in training.benchmark_report)
    runs/invocations.jsonl                 start, end and runs of every ``run`` invocation
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import BENCHMARK_BASELINES
from consensus_env.benchmark import Task, get_task, list_tasks
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from training.args import option, parse
from training.benchmark_report import report
from training.files import write_json
from training.task_runs import LEARNER_ALGOS, evaluate_on_task, train_on_task

COMMANDS = ("list", "run", "report")
RUN_SCHEMA = "consensus_env-benchmark-run/1"
BASELINES_SCHEMA = "consensus_env-benchmark-baselines/1"
#: The classical policies scored on every task (the references of S among them).
BASELINE_POLICIES: tuple[str, ...] = BENCHMARK_BASELINES


@dataclass
class BenchmarkArgs:
    """Arguments of ``consensus-benchmark``."""

    command: str = option("list | run | report", "list", positional=True, choices=COMMANDS)
    algos: list[str] = option("learners to run: ppo, recurrent-ppo, sac", factory=lambda: ["ppo"], nargs="+")
    seeds: str = option("training seeds: a range A-B (inclusive) or a comma list", "0-4")
    tasks: list[str] = option("task ids, 'all' or 'beyond-paper'", factory=lambda: ["all"], nargs="+")
    results: str = option("results folder", "results")
    jobs: int = option("runs at once (processes)", 1)
    budget: int = option("agent-steps per run (0: the task's budget; others are marked in the report)", 0)
    test_seeds: int = option("test seeds scored (0: all of the task's)", 0)
    progress: bool = option("show a progress bar", True)
    docs: str = option("report: the markdown page written", "docs/results.md")
    json: str = option("report: the results JSON (default RESULTS/v1.json)", "")
    figure: str = option("report: the performance-profile figure ('' for none)",
                         "docs/figures/v1-performance-profile.png")
    reps: int = option("report: bootstrap replicates", 10_000)


def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,3,7"`` -> ``[0, 3, 7]``."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-", 1))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise InvalidParameterError(f"--seeds: must be a range A-B or a comma list of ints >= 0, "
                                    f"got {text!r}")
    return seeds


def resolve_tasks(names: Sequence[str]) -> list[Task]:
    """Task ids, ``all`` or ``beyond-paper`` -> tasks (in the benchmark's order, no repeats)."""
    out: dict[str, Task] = {}
    for name in names:
        if name == "all":
            out.update({t: get_task(t) for t in list_tasks()})
        elif name == "beyond-paper":
            out.update({t: get_task(t) for t in list_tasks() if not get_task(t).paper_theory})
        else:
            task = get_task(name)
            out[task.id] = task
    order = list_tasks()
    return sorted(out.values(), key=lambda t: order.index(t.id))


def describe_tasks() -> str:
    """The ``list`` output."""
    lines = []
    for t in list_tasks():
        task = get_task(t)
        lines.append(f"{task.describe()}\n    gym id {task.gym_id}, definition hash {task.definition_hash()}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- running
def run_dir(results: str | Path, task_id: str, algo: str, seed: int) -> Path:
    return Path(results) / "runs" / task_id / algo / f"seed{seed}"


def score_baselines(task: Task, results: str | Path, test_count: int | None) -> Path:
    """``runs/<task>/baselines.json``: the classical policies on the test seeds (and the symmetry
    split); computed once (kept if present for the same seeds and task definition)."""
    path = Path(results) / "runs" / task.id / "baselines.json"
    seeds = task.seeds("test", test_count)
    if path.is_file():
        old = json.loads(path.read_text(encoding="utf-8"))
        same_seeds = old.get("seeds") == [seeds[0], seeds[-1] + 1]
        if old.get("definition_hash") == task.definition_hash() and same_seeds:
            return path
    t0 = time.perf_counter()
    ev = evaluate_on_task(task, BASELINE_POLICIES, count=test_count, symmetry=True)
    write_json(path, {"schema": BASELINES_SCHEMA, **ev.to_json(), "wall_s": time.perf_counter() - t0})
    return path


def run_one(task_id: str, algo: str, seed: int, results: str, budget: int, test_count: int) -> dict[str, Any]:
    """Train and score one run (a process of the pool runs this); returns its ``scores.json``."""
    task = get_task(task_id)
    out = run_dir(results, task_id, algo, seed)
    train = train_on_task(task, algo, seed, out, budget=budget or None)
    t0 = time.perf_counter()
    spec = f"sb3:{out}"
    ev = evaluate_on_task(task, [spec], count=test_count or None, symmetry=True)
    s = ev.scores[spec]
    sym = {case: float(np.mean(v.primary)) for case, v in ev.symmetry[spec].items()}
    scores = {"schema": RUN_SCHEMA, "task": task.id, "definition_hash": task.definition_hash(), "algo": algo,
              "framework": "sb3", "seed": seed, "budget": budget or task.budget,
              "agent_steps": train["agent_steps"], "train_wall_s": train["wall_s"],
              "eval_wall_s": time.perf_counter() - t0, "split": "test",
              "seeds": [ev.seeds[0], ev.seeds[-1] + 1],
              "J": float(np.mean(s.primary)), "episodes": s.as_dict(), "symmetry_J": sym}
    write_json(out / "scores.json", scores)
    return scores


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def run(args: BenchmarkArgs, out: Any = None) -> list[dict[str, Any]]:
    """The ``run`` command: baselines first, then every missing run."""
    out = sys.stdout if out is None else out
    for algo in args.algos:
        if algo not in LEARNER_ALGOS:
            raise InvalidParameterError(f"--algos: must be among {list(LEARNER_ALGOS)}, got {algo!r}")
    if args.jobs < 1 or args.budget < 0 or args.test_seeds < 0:
        raise InvalidParameterError("--jobs must be >= 1, --budget and --test-seeds >= 0")
    tasks, seeds = resolve_tasks(args.tasks), parse_seeds(args.seeds)
    started = time.time()
    for task in tasks:
        score_baselines(task, args.results, args.test_seeds or None)
    todo = [(t.id, a, s) for t in tasks for a in args.algos for s in seeds
            if not (run_dir(args.results, t.id, a, s) / "scores.json").is_file()]
    skipped = len(tasks) * len(args.algos) * len(seeds) - len(todo)
    print(f"consensus-benchmark run: {len(todo)} runs to do, {skipped} already done", file=out, flush=True)
    done: list[dict[str, Any]] = []
    bar = _bar(len(todo), args.progress)
    try:
        if args.jobs == 1:
            _init_worker()
            for task_id, algo, seed in todo:
                done.append(run_one(task_id, algo, seed, args.results, args.budget, args.test_seeds))
                _report_run(done[-1], out, bar)
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx, initializer=_init_worker) as pool:
                futures = [pool.submit(run_one, t, a, s, args.results, args.budget, args.test_seeds)
                           for t, a, s in todo]
                for f in as_completed(futures):
                    done.append(f.result())
                    _report_run(done[-1], out, bar)
    finally:
        if bar is not None:
            bar.close()
        log = Path(args.results) / "runs" / "invocations.jsonl"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a", encoding="utf-8") as stream:
            stream.write(json.dumps({"start": started, "end": time.time(), "runs": len(done),
                                "jobs": args.jobs, "algos": args.algos, "tasks": [t.id for t in tasks],
                                "seeds": seeds}) + "\n")
    return done


def _bar(total: int, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm comes with the train extra
        return None
    return tqdm(total=total, desc="consensus-benchmark", unit="run", file=sys.stderr)


def _report_run(s: dict[str, Any], out: Any, bar: Any) -> None:
    if bar is not None:
        bar.update(1)
    print(f"{s['task']} {s['algo']} seed {s['seed']}: J {s['J']:.3f} ({s['agent_steps']} agent-steps in "
          f"{s['train_wall_s']:.0f} s)", file=out, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``consensus-benchmark``."""
    try:
        args = parse(BenchmarkArgs, argv, "consensus-benchmark", (__doc__ or "").split("\n\n")[0])
        if args.command == "list":
            print(describe_tasks())
        elif args.command == "run":
            run(args)
        else:
            for path in report(args):
                print(f"wrote {path}")
    except ConsensusEnvError as exc:
        print(f"consensus-benchmark: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
