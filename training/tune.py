"""``consensus-tune``: tune the classical baselines of a benchmark task, or a learner, on validation seeds.

``consensus-tune --task Ring10-v1`` tunes ``adaptive-tuned`` (``k``, ``gamma``, the projection
bound's factor ``w_max_factor``) and ``fixed-gain-tuned`` (``k``) to the lowest mean primary
metric ``J`` over the task's validation seeds (never its test seeds), with optuna's TPE sampler
(seed ``--sampler-seed``) for a declared number of trials, the paper's settings enqueued as the
first trial. It prints the best values; ``--write`` stores them in the package data
(``consensus_env/benchmark/tuned.json``, what ``--policy adaptive-tuned`` loads), ``--output
PATH`` in another file of the same format.

Search space (log-uniform): ``k`` in [0.1, 100] (on a task that declares ``tuning_k_max``, the v2
tasks, [0.1, tuning_k_max]: inside the sampled-data stable range), ``gamma`` in [0.1, 1000],
``w_max_factor`` in [0.25, 4] (times :func:`baselines.adaptive.default_w_max`). Declared budget: 80
trials for ``adaptive-tuned``, 25 for ``fixed-gain-tuned``, 32 validation seeds each.

Learners (tuning parity): ``consensus-tune --algo native-ppo --track large-budget --write`` tunes a
native learner's hyperparameters (:data:`LEARNER_SPACE`: learning rate, rollout length and rows,
minibatch, epochs, ``gamma``, GAE ``lambda``, initial log-std, entropy bonus, observation
normalisation, the centralised critic's global features; value normalisation stays on) with the same
sampler, one config for every task as the field does: a trial trains
the config on each of the tuning tasks (:data:`LEARNER_TUNING`: training seed 0, the declared
agent-steps per task) and scores the mean validation ``S`` over those tasks (the track's validation
seeds, never the test seeds); the shipped config is the first trial. ``--write`` stores the best
config, its search space and the tuning record in ``training/configs/<algo>.json``, what
``consensus-benchmark run`` trains with. Declared budgets (trials x tasks x agent-steps):
:data:`LEARNER_TUNING`.
"""

from __future__ import annotations

import json
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task, get_task, get_track, list_tasks, run_episodes
from consensus_env.benchmark.score import TUNED_FILE, TUNED_POLICIES
from consensus_env.errors import InvalidParameterError
from training import cli
from training.args import option, parse
from training.files import write_json
from training.learners import NATIVE_LEARNERS, Run, get_learner, native_config
from training.native.config import PPOConfig
from training.scoring import TaskScorer

#: The declared tuning budget: trials per tuned baseline.
TRIALS: dict[str, int] = {"adaptive-tuned": 80, "fixed-gain-tuned": 25}
#: The search space: name -> (low, high), sampled log-uniformly.
SPACE: dict[str, dict[str, tuple[float, float]]] = {
    "adaptive-tuned": {"k": (0.1, 100.0), "gamma": (0.1, 1000.0), "w_max_factor": (0.25, 4.0)},
    "fixed-gain-tuned": {"k": (0.1, 100.0)},
}
#: The first trial of each search: the paper's settings.
FIRST_TRIAL: dict[str, dict[str, float]] = {"adaptive-tuned": {"k": 5.0, "gamma": 5.0, "w_max_factor": 1.0},
                                            "fixed-gain-tuned": {"k": 5.0}}


#: The learners' search space: name -> ("log", low, high) | ("float", low, high) | ("choice", values).
LEARNER_SPACE: dict[str, tuple[Any, ...]] = {
    "lr": ("log", 1e-4, 3e-3),
    "agent_rows": ("choice", [40, 80, 160, 320, 640, 1280]),
    "rollout_steps": ("choice", [32, 64, 128, 256]),
    "minibatch": ("choice", [256, 512, 1024, 2048, 4096, 8192, 16384]),
    "epochs": ("choice", [3, 5, 10, 15]),
    "gamma": ("choice", [0.95, 0.98, 0.99, 0.995]),
    "gae_lambda": ("float", 0.8, 1.0),
    "log_std_init": ("float", -3.0, 0.0),
    "ent_coef": ("choice", [0.0, 1e-4, 1e-3, 1e-2]),
    "norm_obs": ("choice", [True, False]),
    "central_critic": ("choice", [True, False]),
}
#: The declared learner tuning budgets: per track, trials, the tuning tasks and agent-steps per task.
LEARNER_TUNING: dict[str, dict[str, Any]] = {
    "sample-efficiency-v1": {"trials": 16, "tasks": ["Ring10-v1", "Ring10TV-v1", "SmallWorld20Links-v1"],
                             "agent_steps": 200_000},
    "large-budget-v1": {"trials": 12, "tasks": ["Ring10-v1", "Ring10TV-v1", "SmallWorld20Links-v1"],
                        "agent_steps": 1_000_000},
}


@dataclass
class TuneArgs:
    """Arguments of ``consensus-tune``."""

    task: list[str] = option("benchmark task ids (consensus-benchmark list); 'all' for every task; with "
                             "--algo the tuning tasks (default: the declared ones)", factory=list, nargs="+")
    algo: str = option("tune this native learner's hyperparameters instead of the baselines "
                       "(native-ppo, native-gru, native-residual)", "")
    track: str = option("--algo: the budget track tuned for", "sample-efficiency-v1")
    agent_steps: int = option("--algo: agent-steps per task and trial (0: the declared budget)", 0)
    policy: list[str] = option("baselines to tune: adaptive-tuned, fixed-gain-tuned",
                               factory=lambda: list(TUNED_POLICIES), nargs="+")
    trials: int = option("trials per baseline (0: the declared budget, 80 for adaptive-tuned and 25 for "
                         "fixed-gain-tuned)", 0)
    sampler_seed: int = option("seed of optuna's TPE sampler", 0)
    seeds: int = option("validation seeds used (0: all of the task's)", 0)
    write: bool = option("store the results in the package data (consensus_env/benchmark/tuned.json)",
                         False)
    output: str = option("also write the results table to this JSON file", "")


def objective(task: Task, policy: str, params: dict[str, Any], seeds: Sequence[int]) -> float:
    """Mean primary metric of ``policy`` with ``params`` on ``seeds`` (the tuning objective)."""
    scores = run_episodes(task.make_env_kwargs("controller"), baseline_factory(policy, task, params), seeds)
    return float(np.mean(scores.primary))


def search_space(task: Task, policy: str) -> dict[str, tuple[float, float]]:
    """:data:`SPACE` of ``policy``, its gain ``k`` capped at the task's ``tuning_k_max``."""
    space = dict(SPACE[policy])
    if task.tuning_k_max is not None:
        lo, hi = space["k"]
        space["k"] = (lo, min(hi, float(task.tuning_k_max)))
    return space


def tune(task: Task, policy: str, *, trials: int, sampler_seed: int = 0, seeds: Sequence[int] | None = None
         ) -> dict[str, Any]:
    """Tune ``policy`` on ``task`` (module docstring); returns ``{"params", "validation_J", "tuning"}``."""
    try:
        import optuna
    except ImportError:
        raise InvalidParameterError("consensus-tune needs optuna: pip install 'consensus_env[benchmark]'"
                                    ) from None
    if policy not in SPACE:
        raise InvalidParameterError(f"--policy: must be one of {list(SPACE)}, got {policy!r}")
    if isinstance(trials, bool) or trials < 1:
        raise InvalidParameterError(f"--trials: must be >= 1, got {trials!r}")
    val = list(seeds) if seeds is not None else task.seeds("validation")
    space = search_space(task, policy)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=sampler_seed))
    study.enqueue_trial(FIRST_TRIAL[policy])

    def trial_objective(trial: Any) -> float:
        params = {name: trial.suggest_float(name, lo, hi, log=True) for name, (lo, hi) in space.items()}
        return objective(task, policy, params, val)

    study.optimize(trial_objective, n_trials=trials)
    best = {name: float(v) for name, v in study.best_params.items()}
    return {"params": best, "validation_J": float(study.best_value),
            "tuning": {"sampler": f"optuna TPESampler(seed={sampler_seed})", "optuna": optuna.__version__,
                       "trials": trials, "space": {k: list(v) for k, v in space.items()},
                       "first_trial": FIRST_TRIAL[policy], "validation_seeds": [val[0], val[-1] + 1],
                       "objective": "mean primary metric J over the validation seeds"}}


def package_table_path() -> Path:
    """The package data file of the tuned values (in the source tree of an editable install)."""
    return Path(str(resources.files("consensus_env.benchmark").joinpath(TUNED_FILE)))


def merge(table: dict[str, Any], task_id: str, policy: str, result: dict[str, Any]) -> dict[str, Any]:
    """``table`` with ``result`` stored as ``table[task_id][policy]`` (params) and its tuning record."""
    entry = dict(table.get(task_id, {}))
    entry[policy] = result["params"]
    tuning = dict(entry.get("_tuning", {}))
    tuning[policy] = {**result["tuning"], "validation_J": result["validation_J"]}
    entry["_tuning"] = tuning
    return {**table, task_id: entry}


def _suggest(trial: Any, name: str, dist: tuple[Any, ...]) -> Any:
    kind = dist[0]
    if kind == "log":
        return trial.suggest_float(name, dist[1], dist[2], log=True)
    if kind == "float":
        return trial.suggest_float(name, dist[1], dist[2])
    return trial.suggest_categorical(name, list(dist[1]))


def tune_learner(algo: str, track: str, *, tasks: Sequence[Task], trials: int, agent_steps: int,
                 sampler_seed: int = 0, out: Any = None) -> dict[str, Any]:
    """Tune native learner ``algo`` for ``track`` (module docstring); returns the config table entry
    ``{"config", "tuning"}``."""
    try:
        import optuna
    except ImportError:
        raise InvalidParameterError("consensus-tune needs optuna: pip install 'consensus_env[benchmark]'"
                                    ) from None
    if algo not in NATIVE_LEARNERS:
        raise InvalidParameterError(f"--algo: must be one of {list(NATIVE_LEARNERS)}, got {algo!r}")
    tr = get_track(track)
    if isinstance(trials, bool) or trials < 1 or agent_steps < 1:
        raise InvalidParameterError(f"--trials and --agent-steps: must be >= 1, got {trials}, {agent_steps}")
    learner = get_learner(algo)
    first = native_config(algo, tr.id)
    defaults = PPOConfig().to_dict()
    start = {k: first.get(k, defaults.get(k)) for k in LEARNER_SPACE}  # the first trial: the shipped config
    for k, dist in LEARNER_SPACE.items():
        inside = (dist[1] <= start[k] <= dist[2]) if dist[0] in ("log", "float") else start[k] in dist[1]
        if not inside:
            raise InvalidParameterError(f"training/configs/{algo}.json: {tr.id}'s {k}={start[k]!r} lies "
                                        f"outside "
                                        f"the search space {dist}")
    scorers = {t.id: TaskScorer(t, count=tr.validation_count) for t in tasks}
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.TPESampler(seed=sampler_seed))
    study.enqueue_trial(start)
    def objective(trial: Any) -> float:
        config = {**first, **{k: _suggest(trial, k, d) for k, d in LEARNER_SPACE.items()}}
        values = []
        with tempfile.TemporaryDirectory() as tmp:
            for t in tasks:
                run = Run(task=t, seed=0, out=Path(tmp) / t.id, budget=agent_steps, track=tr.id,
                          curve=[agent_steps], evaluate=scorers[t.id])
                summary = learner.train(run, config)
                values.append(float(summary["curve"][-1]["value"]) if summary["curve"] else float("-inf"))
        value = float(np.mean(values))
        if out is not None:
            each = ", ".join(f"{v:.2f}" for v in values)
            print(f"trial {trial.number}: mean validation S {value:.3f} ({each})", file=out, flush=True)
        return value

    study.optimize(objective, n_trials=trials)
    best = {**first, **study.best_params}
    return {"config": best, "tuning": {
        "sampler": f"optuna TPESampler(seed={sampler_seed})", "optuna": optuna.__version__, "trials": trials,
        "tasks": [t.id for t in tasks], "agent_steps_per_task": agent_steps, "training_seed": 0,
        "validation_seeds": tr.validation_count, "objective": "mean validation S over the tasks",
        "best_value": float(study.best_value), "first_trial": first,
        "space": {k: list(v) for k, v in LEARNER_SPACE.items()},
        "trial_values": [float(t.value) if t.value is not None else None for t in study.trials]}}


def config_path(algo: str) -> Path:
    """The package data file of a native learner's configs (in the source tree of an editable install)."""
    return Path(str(resources.files("training.configs").joinpath(f"{algo}.json")))


def run_learner(args: TuneArgs, out: Any) -> dict[str, Any]:
    """``consensus-tune --algo NAME``."""
    track = get_track(args.track)
    declared = LEARNER_TUNING[track.id]
    tasks = [get_task(n) for n in (args.task or declared["tasks"])]
    trials = args.trials or int(declared["trials"])
    steps = args.agent_steps or int(declared["agent_steps"])
    print(f"consensus-tune --algo {args.algo}: {trials} trials x {len(tasks)} tasks x {steps:,} agent-steps "
          f"({trials * len(tasks) * steps:,} agent-steps) for {track.id}", file=out, flush=True)
    entry = tune_learner(args.algo, track.id, tasks=tasks, trials=trials, agent_steps=steps,
                         sampler_seed=args.sampler_seed, out=out)
    print(f"best: mean validation S {entry['tuning']['best_value']:.3f} with {entry['config']}", file=out)
    table = json.loads(config_path(args.algo).read_text(encoding="utf-8"))
    table.setdefault("tracks", {})[track.id] = entry
    if args.write:
        write_json(config_path(args.algo), table, what="--write")
        print(f"wrote {config_path(args.algo)}", file=out)
    if args.output:
        write_json(args.output, table, what="--output")
        print(f"wrote {args.output}", file=out)
    return table


def run(args: TuneArgs, out: Any = None) -> dict[str, Any]:
    out = sys.stdout if out is None else out
    if args.algo:
        return run_learner(args, out)
    names = list_tasks() if args.task == ["all"] else args.task
    if not names:
        raise InvalidParameterError("--task: name at least one task (consensus-benchmark list), or 'all'")
    tasks = [get_task(n) for n in names]
    for p in args.policy:
        if p not in SPACE:
            raise InvalidParameterError(f"--policy: must be among {list(SPACE)}, got {p!r}")
    path = package_table_path()
    table: dict[str, Any] = json.loads(path.read_text(encoding="utf-8")) if args.write else {}
    for task in tasks:
        seeds = task.seeds("validation", args.seeds or None)
        for policy in args.policy:
            result = tune(task, policy, trials=args.trials or TRIALS[policy], sampler_seed=args.sampler_seed,
                          seeds=seeds)
            values = ", ".join(f"{k}={v:.4g}" for k, v in result["params"].items())
            print(f"{task.id} {policy}: {values} (validation J {result['validation_J']:.4f}, "
                  f"{result['tuning']['trials']} trials)", file=out, flush=True)
            table = merge(table, task.id, policy, result)
    if args.write:
        write_json(path, table, what="--write")
        print(f"wrote {path}", file=out)
    if args.output:
        write_json(args.output, table, what="--output")
        print(f"wrote {args.output}", file=out)
    return table


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``consensus-tune``."""
    def body() -> None:
        run(parse(TuneArgs, argv, "consensus-tune", (__doc__ or "").split("\n\n")[0]))

    return cli.run("consensus-tune", body)


__all__ = ["FIRST_TRIAL", "SPACE", "TRIALS", "TuneArgs", "main", "merge", "objective", "tune"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
