"""``consensus-tune``: tune the classical baselines of a benchmark task on its validation seeds.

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
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task, get_task, list_tasks, run_episodes
from consensus_env.benchmark.score import TUNED_FILE, TUNED_POLICIES
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from training.args import option, parse
from training.files import write_json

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


@dataclass
class TuneArgs:
    """Arguments of ``consensus-tune``."""

    task: list[str] = option("benchmark task ids (consensus-benchmark list); 'all' for every task",
                             factory=list, nargs="+")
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


def run(args: TuneArgs, out: Any = None) -> dict[str, Any]:
    out = sys.stdout if out is None else out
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
    try:
        run(parse(TuneArgs, argv, "consensus-tune", (__doc__ or "").split("\n\n")[0]))
    except ConsensusEnvError as exc:
        print(f"consensus-tune: error: {exc}", file=sys.stderr)
        return 2
    return 0


__all__ = ["FIRST_TRIAL", "SPACE", "TRIALS", "TuneArgs", "main", "merge", "objective", "tune"]

if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
