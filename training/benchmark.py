"""``consensus-benchmark``: the benchmark's tasks and tracks, the learners' runs, the report.

* ``consensus-benchmark list``: the tasks (id, agents, horizon, budget, what makes each hard, the
  Gymnasium id in its ``consensus_env:`` form, which works in spawned workers too) and the tracks.
* ``consensus-benchmark run --tracks large-budget --algos native-ppo --seeds 0-4 --tasks v2``:
  scores every task's classical baselines once (test seeds, the symmetry split, the tuned gains'
  sensitivity, the test cases; validation seeds for the learning curves), then trains every
  (task, track, learner, seed) run with :mod:`training.learners` (the task's env, the track's
  budget, the task's training seeds), recording validation ``S`` at the track's learning-curve
  points, and scores the saved policy on the test seeds. Resumable: a run whose ``scores.json``
  exists is skipped; a run another process is working on (its ``claim`` file names a live
  process) is skipped too, so two ``run`` commands on one folder share the work. ``--jobs N`` runs
  N at once (one torch thread each); ``--executor ray`` sends the runs to a Ray cluster instead
  (``--address``; default a local Ray instance; the ``distributed`` extra), writing the same layout.
  The clone learners (``clone-*``, the interface ceilings) do not depend on a track: they run once
  per task and seed under ``ceiling/``.
* ``consensus-benchmark report``: :mod:`training.benchmark_report` (the results page, the results
  JSON of each benchmark version and the figures; written next to ``--results`` unless ``--docs``
  names the page).

Everything is checked before anything runs (task, track and learner names, seeds, the budget, the
results folder). The folder's layout: :mod:`training.results_layout`.

``consensus-eval --task <task> --policy policy:RESULTS/runs/<task>/<track>/<learner>/seed<k>`` scores
one run again.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import BENCHMARK_BASELINES, baseline_factory
from consensus_env.benchmark import (
    SYMMETRY_CASES,
    EpisodeScores,
    Task,
    Track,
    get_task,
    get_track,
    list_tasks,
    list_tracks,
    normalised_score,
    run_episodes,
    select_tasks,
    tuned_parameters,
)
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import load_policy
from training import cli
from training.args import option, parse, read_json
from training.benchmark_report import report
from training.evaluation.stats import t_interval
from training.files import check_writable, write_json
from training.learners import CLONE_LEARNERS, LEARNERS, Run, get_learner
from training.policies import bind_factory
from training.results_layout import (
    BASELINES_SCHEMA,
    CEILING,
    FLOOR,
    REFERENCE,
    RUN_SCHEMA,
    run_dir,
    runs_root,
)
from training.scoring import TaskScorer
from training.threads import set_torch_threads

COMMANDS = ("list", "run", "report")
EXECUTORS = ("local", "ray")
#: The tuned gains' sensitivity: ``S`` of each tuned baseline with its ``k`` times these factors.
SENSITIVITY = (0.9, 1.1)
#: Training seeds a run may use (the train range holds 1000 seeds of 1000 rows).
MAX_TRAINING_SEED = 999
PROG = "consensus-benchmark"


@dataclass
class RunArgs:
    """Arguments of ``consensus-benchmark run``."""

    tasks: list[str] = option(
        "task ids, a suite (v1, v2), 'all' or 'beyond-paper'", factory=lambda: ["v2"], nargs="+"
    )
    tracks: list[str] = option(
        lambda: f"budget tracks ({', '.join(list_tracks())}; the bare name works)",
        factory=lambda: ["sample-efficiency-v1"],
        nargs="+",
    )
    algos: list[str] = option(
        lambda: f"learners ({', '.join(LEARNERS)})", factory=lambda: ["native-ppo"], nargs="+"
    )
    seeds: str = option("training seeds: a range A-B (inclusive) or a comma list", "0-4")
    results: str = option("results folder", "results")
    jobs: int = option("runs at once (processes, one torch thread each)", 1)
    executor: str = option("where runs go: local processes or a Ray cluster", "local", choices=EXECUTORS)
    address: str = option("--executor ray: the cluster's address for ray.init ('' starts a local Ray)", "")
    budget: int = option("agent-steps per run instead of the track's (such runs are reported apart)", 0)
    test_seeds: int = option("test seeds scored (0: all of the task's); fewer are reported apart", 0)
    progress: bool = option("show a progress bar", True)


@dataclass
class ReportArgs:
    """Arguments of ``consensus-benchmark report``."""

    results: str = option("results folder", "results")
    docs: str = option(
        "the results page (default RESULTS/results.md; the shipped page is docs/results.md)", ""
    )
    figures: str = option("the figures' folder ('': a figures/ folder beside the page)", "")
    reps: int = option("bootstrap replicates", 10_000)


@dataclass
class ListArgs:
    """Arguments of ``consensus-benchmark list`` (none)."""


COMMAND_ARGS: dict[str, type] = {"list": ListArgs, "run": RunArgs, "report": ReportArgs}


# ---------------------------------------------------------------------------- checks
def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` -> ``[0, 1, 2, 3, 4]``; ``"0,3,7"`` -> ``[0, 3, 7]``: ASCII digits only, no empty
    items, each seed in ``0..MAX_TRAINING_SEED``."""

    def number(item: str) -> int:
        item = item.strip()
        if not item or not item.isascii() or not item.isdigit():
            raise ValueError(item)
        return int(item)

    try:
        if "-" in text:
            lo, hi = (number(v) for v in text.split("-", 1))
            if hi < lo:
                raise ValueError(text)
            seeds = list(range(lo, min(hi, MAX_TRAINING_SEED + 1) + 1))
            too_large = hi > MAX_TRAINING_SEED
        else:
            seeds = [number(v) for v in text.split(",")]
            too_large = max(seeds) > MAX_TRAINING_SEED
    except ValueError:
        raise InvalidParameterError(
            f"--seeds: must be a range A-B or a comma list of ints in 0..{MAX_TRAINING_SEED}, got {text!r}"
        ) from None
    if too_large:
        raise InvalidParameterError(f"--seeds: training seeds go up to {MAX_TRAINING_SEED}, got {text!r}")
    return list(dict.fromkeys(seeds))


def check_args(args: RunArgs) -> tuple[list[Task], list[Track], list[int]]:
    """Every argument of ``run`` checked before anything runs: ``(tasks, tracks, seeds)``."""
    for algo in args.algos:
        get_learner(algo)
    tracks = [get_track(t) for t in args.tracks]
    tasks = select_tasks(args.tasks)
    seeds = parse_seeds(args.seeds)
    for name, value in (("--jobs", args.jobs), ("--budget", args.budget), ("--test-seeds", args.test_seeds)):
        if isinstance(value, bool) or not isinstance(value, int) or value < (1 if name == "--jobs" else 0):
            raise InvalidParameterError(
                f"{name}: must be an int >= {1 if name == '--jobs' else 0}, got {value!r}"
            )
    for task in tasks:
        if args.test_seeds:
            task.seeds("test", args.test_seeds)
    check_writable(Path(args.results) / "runs", "--results", directory=True)
    if args.executor == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise InvalidParameterError(
                "--executor ray: ray is not installed (pip install 'consensus_env[distributed]')"
            )
    return tasks, tracks, seeds


# ---------------------------------------------------------------------------- layout
def claim(folder: Path) -> bool:
    """Take the run in ``folder`` for this process (an ``O_EXCL`` ``claim`` file naming the host and
    process); ``False`` when a live process on this host, or another host, holds it. A claim left by
    a process that is gone is taken over."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "claim"
    mine = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "time": time.time()})
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                other = json.loads(path.read_text(encoding="utf-8"))
                host, pid = other["host"], int(other["pid"])
            except (OSError, ValueError, KeyError, TypeError):
                host, pid = socket.gethostname(), -1  # unreadable: a claim cut short
            if host != socket.gethostname() or _alive(pid):
                return False
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(mine)
        return True
    return False


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def release(folder: Path) -> None:
    (folder / "claim").unlink(missing_ok=True)


# ---------------------------------------------------------------------------- baselines
def _rows(scores: dict[str, EpisodeScores], j_zero: float, j_tuned: float) -> list[dict[str, Any]]:
    out = []
    for policy, s in scores.items():
        j, half = t_interval(s.primary.tolist())
        out.append(
            {
                "policy": policy,
                "J": j,
                "J_ci95": half,
                "S": float(normalised_score(j, j_zero, j_tuned)),
                "final_error": float(np.median(s.final_error)),
                "ise": float(np.mean(s.ise)),
                "effort": float(np.mean(s.effort)),
                "peak_input": float(np.mean(s.peak_input)),
                "diverged": int(s.diverged.sum()),
                "n": len(s.seeds),
            }
        )
    return out


def score_baselines(
    task: Task, results: str | Path, test_count: int | None, validation_count: int
) -> dict[str, Any]:
    """``runs/<task>/baselines.json`` (computed once; kept while the task and seeds are the same)."""
    path = runs_root(results) / task.id / "baselines.json"
    seeds = task.seeds("test", test_count)
    if path.is_file():
        try:
            old = read_json(path, "baselines")
        except InvalidParameterError:
            old = None  # unreadable: computed again
        if (
            isinstance(old, dict)
            and old.get("schema") == BASELINES_SCHEMA
            and old.get("definition_hash") == task.definition_hash()
            and old.get("seeds") == [seeds[0], seeds[-1] + 1]
            and old.get("validation", {}).get("n") == validation_count
        ):
            return old
    t0 = time.perf_counter()
    ckw = task.make_env_kwargs("controller")
    scores = {p: run_episodes(ckw, baseline_factory(p, task), seeds) for p in BENCHMARK_BASELINES}
    j_zero, j_tuned = (float(np.mean(scores[p].primary)) for p in (FLOOR, REFERENCE))
    symmetry = {
        p: {
            c: float(
                np.mean(
                    run_episodes(
                        task.make_env_kwargs("controller", symmetry=c), baseline_factory(p, task), seeds
                    ).primary
                )
            )
            for c in SYMMETRY_CASES
        }
        for p in BENCHMARK_BASELINES
        if p != FLOOR
    }
    sensitivity: dict[str, dict[str, float]] = {}
    for p in ("fixed-gain-tuned", REFERENCE):
        params = tuned_parameters(task.id, p)
        sensitivity[p] = {}
        for f in SENSITIVITY:
            j = float(
                np.mean(
                    run_episodes(
                        ckw, baseline_factory(p, task, {**params, "k": f * params["k"]}), seeds
                    ).primary
                )
            )
            sensitivity[p][f"{f:g}"] = float(normalised_score(j, j_zero, j_tuned))
    val_seeds = task.seeds("validation", validation_count)
    val = {
        p: float(np.mean(run_episodes(ckw, baseline_factory(p, task), val_seeds).primary))
        for p in (FLOOR, REFERENCE)
    }
    cases: dict[str, Any] = {}
    for case in task.test_cases:
        cs = task.seeds("test", case.test_count)
        kw = task.make_env_kwargs("controller", case=case.label)
        cscores = {p: run_episodes(kw, baseline_factory(p, task), cs) for p in BENCHMARK_BASELINES}
        cz, ct = (float(np.mean(cscores[p].primary)) for p in (FLOOR, REFERENCE))
        cases[case.label] = {
            "seeds": [cs[0], cs[-1] + 1],
            "J_zero": cz,
            "J_tuned": ct,
            "summary": _rows(cscores, cz, ct),
            "episodes": {p: s.as_dict() for p, s in cscores.items()},
        }
    out = {
        "schema": BASELINES_SCHEMA,
        "task": task.id,
        "definition_hash": task.definition_hash(),
        "split": "test",
        "seeds": [seeds[0], seeds[-1] + 1],
        "J_zero": j_zero,
        "J_tuned": j_tuned,
        "summary": _rows(scores, j_zero, j_tuned),
        "episodes": {p: s.as_dict() for p, s in scores.items()},
        "symmetry_J": symmetry,
        "sensitivity_S": sensitivity,
        "validation": {
            "seeds": [val_seeds[0], val_seeds[-1] + 1],
            "n": validation_count,
            "J_zero": val[FLOOR],
            "J_tuned": val[REFERENCE],
        },
        "cases": cases,
        "wall_s": time.perf_counter() - t0,
    }
    write_json(path, out)
    return out


# ---------------------------------------------------------------------------- one run
def policy_scores(
    task: Task, saved: Any, seeds: Sequence[int], *, symmetry: str | None = None, case: str | None = None
) -> EpisodeScores:
    """A saved policy's episodes on a task's seeds (its interface's env; a symmetry case or test case)."""
    factory, interface = bind_factory(saved, task)
    return run_episodes(task.make_env_kwargs(interface, symmetry=symmetry, case=case), factory, seeds)


def validation_scorer(task: Task, baselines: dict[str, Any]) -> Callable[[Any], float]:
    """``evaluate(saved policy) -> S`` on the validation seeds of the baselines' record (its references)."""
    val = baselines["validation"]
    return TaskScorer(
        task, split="validation", count=int(val["n"]), j_zero=val["J_zero"], j_tuned=val["J_tuned"]
    )


def run_one(
    task_id: str,
    track_id: str,
    algo: str,
    seed: int,
    results: str,
    budget: int,
    test_count: int,
    validation_count: int,
) -> dict[str, Any] | None:
    """Train and score one run (a worker process or a Ray task runs this); returns its ``scores.json``,
    or ``None`` when another process holds the run."""
    task, track = get_task(task_id), get_track(track_id)
    out = run_dir(results, task.id, track.id, algo, seed)
    if (out / "scores.json").is_file() or not claim(out):
        return None
    try:
        baselines = score_baselines(task, results, test_count or None, validation_count)
        learner = get_learner(algo)
        clone = algo in CLONE_LEARNERS
        steps = track.budget(task) if clone or not budget else budget
        curve = (
            []
            if clone
            else (
                [p for p in track.curve(task) if p <= steps]
                if not budget
                else sorted({int(p) for p in np.geomspace(max(1, steps // 100), steps, 10)})
            )
        )
        summary = learner.train(
            Run(
                task=task,
                seed=seed,
                out=out,
                budget=steps,
                track=track.id,
                curve=curve,
                evaluate=None if clone else validation_scorer(task, baselines),
            )
        )
        write_json(out / "train.json", summary)
        t0 = time.perf_counter()
        saved = load_policy(out / "policy")
        seeds = task.seeds("test", test_count or None)
        s = policy_scores(task, saved, seeds)
        sym = {
            c: float(np.mean(policy_scores(task, saved, seeds, symmetry=c).primary)) for c in SYMMETRY_CASES
        }
        cases = {}
        for c in task.test_cases:
            cs = policy_scores(task, saved, task.seeds("test", c.test_count), case=c.label)
            cases[c.label] = {
                "seeds": [cs.seeds[0], cs.seeds[-1] + 1],
                "J": float(np.mean(cs.primary)),
                "episodes": cs.as_dict(),
            }
        scores = {
            "schema": RUN_SCHEMA,
            "task": task.id,
            "definition_hash": task.definition_hash(),
            "track": CEILING if clone else track.id,
            "track_hash": None if clone else track.definition_hash(),
            "algo": algo,
            "framework": learner.framework,
            "seed": seed,
            "budget": steps,
            "track_budget": clone or not budget,
            "agent_steps": int(summary.get("agent_steps", 0)),
            "train_wall_s": float(summary.get("wall_s", 0.0)),
            "eval_wall_s": time.perf_counter() - t0,
            "split": "test",
            "seeds": [seeds[0], seeds[-1] + 1],
            "J": float(np.mean(s.primary)),
            "episodes": s.as_dict(),
            "symmetry_J": sym,
            "cases": cases,
            "curve": summary.get("curve", []),
            "policy": "policy",
            "versions": saved.spec.versions,
        }
        write_json(out / "scores.json", scores)
        return scores
    finally:
        release(out)


def _init_worker() -> None:
    set_torch_threads(1)  # (without importing torch: a run of classical rows only never needs it)


# ---------------------------------------------------------------------------- the command
def run(args: RunArgs, out: Any = None) -> list[dict[str, Any]]:
    """The ``run`` command: baselines first, then every missing run (module docstring)."""
    out = sys.stdout if out is None else out
    tasks, tracks, seeds = check_args(args)
    validation_count = max(t.validation_count for t in tracks)
    for task in tasks:
        score_baselines(task, args.results, args.test_seeds or None, validation_count)
    todo: list[tuple[str, str, str, int]] = []
    seen: set[Path] = set()
    for task in tasks:
        for track in tracks:
            for algo in args.algos:
                for seed in seeds:
                    folder = run_dir(args.results, task.id, track.id, algo, seed)
                    if folder not in seen and not (folder / "scores.json").is_file():
                        seen.add(folder)
                        todo.append((task.id, track.id, algo, seed))
    total = len(tasks) * len(tracks) * len(args.algos) * len(seeds)
    print(
        f"{PROG} run: {len(todo)} runs to do, {total - len(todo)} already done or shared",
        file=out,
        flush=True,
    )
    log = runs_root(args.results) / "invocations.jsonl"
    record = {
        "id": uuid.uuid4().hex,
        "start": time.time(),
        "end": None,
        "runs": 0,
        "jobs": args.jobs,
        "executor": args.executor,
        "algos": args.algos,
        "tracks": [t.id for t in tracks],
        "tasks": [t.id for t in tasks],
        "seeds": seeds,
    }
    _append(log, record)
    done: list[dict[str, Any]] = []
    bar = _bar(len(todo), args.progress)
    common = (args.results, args.budget, args.test_seeds, validation_count)
    try:
        for result in _execute(args, todo, common):
            if bar is not None:
                bar.update(1)
            if result is not None:
                done.append(result)
                _report_run(result, out)
    finally:
        if bar is not None:
            bar.close()
        _append(log, {**record, "end": time.time(), "runs": len(done)})
    return done


def _execute(args: RunArgs, todo: list[tuple[str, str, str, int]], common: tuple[Any, ...]) -> Any:
    """Yield each run's result as it finishes (``None`` for a run another process holds)."""
    if args.executor == "ray":
        import ray

        ray.init(
            address=args.address or None,
            ignore_reinit_error=True,
            include_dashboard=False,
            log_to_driver=False,
        )
        remote = ray.remote(num_cpus=1)(_ray_run)
        pending = [remote.remote(*item, *common) for item in todo]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
        return
    if args.jobs == 1:
        _init_worker()
        for item in todo:
            yield run_one(*item, *common)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx, initializer=_init_worker) as pool:
        futures = [pool.submit(run_one, *item, *common) for item in todo]
        for f in as_completed(futures):
            yield f.result()


def _ray_run(*args: Any) -> dict[str, Any] | None:
    _init_worker()
    return run_one(*args)


def _append(log: Path, record: dict[str, Any]) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a", encoding="utf-8") as stream:
        stream.write(json.dumps(record) + "\n")
        stream.flush()
        os.fsync(stream.fileno())


def _bar(total: int, enabled: bool) -> Any:
    if not enabled or total == 0:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm comes with the train extra
        return None
    return tqdm(total=total, desc=PROG, unit="run", file=sys.stderr)


def _report_run(s: dict[str, Any], out: Any) -> None:
    asked = "" if s["track_budget"] or s["agent_steps"] == s["budget"] else f" (asked {s['budget']:,})"
    print(
        f"{s['task']} {s['track']} {s['algo']} seed {s['seed']}: J {s['J']:.3f} ({s['agent_steps']:,} "
        f"agent-steps{asked} in {s['train_wall_s']:.0f} s)",
        file=out,
        flush=True,
    )


def describe() -> str:
    """The ``list`` output: tasks, then tracks."""
    lines = []
    for t in list_tasks():
        task = get_task(t)
        lines.append(
            f"{task.describe()}\n    gym id consensus_env:{task.gym_id}, definition hash "
            f"{task.definition_hash()}"
        )
    for t in list_tracks():
        track = get_track(t)
        lines.append(
            f"track {track.id}: {track.summary}; {track.curve_points} learning-curve points on "
            f"{track.validation_count} validation seeds, {track.training_seeds} training seeds "
            f"(hash {track.definition_hash()})"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``consensus-benchmark COMMAND [options]`` (``COMMAND --help``: its own options)."""
    args_in = list(sys.argv[1:] if argv is None else argv)

    def body() -> None:
        if not args_in or args_in[0] not in COMMANDS:
            import argparse

            p = argparse.ArgumentParser(
                prog=PROG, description=(__doc__ or "").split("\n\n")[0].replace("``", "")
            )
            p.add_argument("command", choices=COMMANDS, help="list | run | report (each has its own --help)")
            p.parse_args(args_in[:1])
            return
        command, rest = args_in[0], args_in[1:]
        cls = COMMAND_ARGS[command]
        args: Any = parse(cls, rest, f"{PROG} {command}", (cls.__doc__ or "").replace("``", ""))
        if command == "list":
            print(describe())
        elif command == "run":
            run(args)
        else:
            for path in report(args):
                print(f"wrote {path}")

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
