"""``consensus-benchmark report``: the results page, one results JSON per benchmark version and the
figures, from the runs under ``RESULTS/runs`` (:mod:`training.benchmark`).

Scores: a run's ``J`` is its mean primary metric over the task's test seeds; its normalised score
``S = (J_zero - J) / (J_zero - J_adaptive-tuned)`` uses the baselines' ``J`` on the same seeds (on a
test case, that case's). Per (track, learner) over a suite's tasks: ``S`` of every (task, seed) run;
the IQM and the mean with stratified-bootstrap 95% intervals, the probability of improvement over
``adaptive-tuned`` (whose ``S`` is 1 on every task by definition), and the learning curve: the IQM of
validation ``S`` at each of the track's curve points (fractions of the budget) with its interval.
The effort columns price what ``J`` does not: ``effort = int u^2 dt / s0^2`` and ``ISE`` (agents'
means), ``peak |u| / s0``, and the diverged episodes. All statistics come from
:mod:`consensus_env.benchmark.aggregate`.

Writes (default next to ``--results``; ``--docs docs/results.md`` for the shipped page):
``results.md``, ``RESULTS/v1.json`` and ``RESULTS/v2.json`` (schema
``consensus_env-benchmark-results/2``: ``suite``, ``tasks`` (per task its definition hash, the
baselines' rows and ``sensitivity_S``, the test cases), ``tracks``, ``runs`` (every run of the
suite's tasks: ``task``, ``track``, ``algo``, ``seed``, ``J``, ``S``, ``effort``, ``peak_input``,
``ise``, ``diverged``, ``curve`` (validation ``S`` per point), ``cases`` (``S`` per test case),
``symmetry_dJ``, ``budget``, ``agent_steps``, wall times, ``policy`` (its folder)), ``aggregate``
(per track and learner: ``IQM_S``, ``mean_S``, ``P_improvement_vs_adaptive-tuned`` as ``{"point",
"ci95"}``, and ``curve``: ``{"fractions", "IQM", "ci95"}``), ``compute``), and the figures
``learning-curves.png`` and ``score-profile.png``.

Adding rows from another framework: save the policy in the safe format (``consensus-export``) under
``RESULTS/runs/<task>/<track>/<algo>/seed<k>/policy`` and write its ``scores.json`` as
:func:`training.benchmark.run_one` does (or let ``consensus-benchmark run`` score it), then
``report``. Runs whose task hash, track hash or test seeds differ from the current ones are left out
and listed; a file that cannot be read is skipped with a warning naming it.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import BENCHMARK_BASELINES
from consensus_env.benchmark import (
    SUITES,
    SYMMETRY_CASES,
    get_task,
    get_track,
    list_tasks,
    list_tracks,
    normalised_score,
)
from consensus_env.benchmark import aggregate as agg
from consensus_env.errors import InvalidParameterError
from training.args import read_json
from training.files import write_json, write_text
from training.learners import CLONE_LEARNERS, LEARNERS
from training.results_layout import (
    BASELINES_SCHEMA,
    CEILING,
    REFERENCE,
    RESULTS_SCHEMA,
    RUN_SCHEMA,
    runs_root,
)

TAUS = np.round(np.linspace(-0.5, 1.5, 81), 6)
CURVE_REPS = 2000
EFFORT_KEYS = ("effort", "peak_input", "ise")


def _read(path: Path, what: str, warn: bool) -> dict[str, Any] | None:
    """A results file as a dict; ``None`` (with a warning when ``warn``) if unreadable or not an object."""
    try:
        data = read_json(path, what)
    except InvalidParameterError as exc:
        if not warn:
            raise
        warnings.warn(f"skipped {path}: {exc}", UserWarning, stacklevel=2)
        return None
    if not isinstance(data, dict):
        if not warn:
            raise InvalidParameterError(f"{what}: {path} does not hold a JSON object")
        warnings.warn(f"skipped {path}: not a JSON object", UserWarning, stacklevel=2)
        return None
    return data


def _episode_means(ep: dict[str, Any]) -> dict[str, float]:
    out = {k: float(np.nanmean(ep[k])) if ep.get(k) else float("nan") for k in EFFORT_KEYS}
    out["diverged"] = int(np.sum(ep.get("diverged", [])))
    return out


def collect(results: str | Path) -> dict[str, Any]:
    """Every task's baselines and every valid run under ``RESULTS/runs``; ``skipped`` lists the rest."""
    root = runs_root(results)
    tasks: dict[str, Any] = {}
    runs: list[dict[str, Any]] = []
    skipped: list[str] = []
    track_hashes = {t: get_track(t).definition_hash() for t in list_tracks()}
    for task_id in list_tasks():
        task = get_task(task_id)
        bpath = root / task_id / "baselines.json"
        if not bpath.is_file():
            continue
        base = _read(bpath, "baselines", warn=False)
        assert base is not None
        definition_hash = task.definition_hash()
        if base.get("schema") != BASELINES_SCHEMA or base.get("definition_hash") != definition_hash:
            skipped.append(f"{bpath} (another task definition or schema)")
            continue
        try:
            j_zero, j_tuned = float(base["J_zero"]), float(base["J_tuned"])
            rows = {r["policy"]: r for r in base["summary"]}
            baselines = {
                p: {
                    **{
                        k: rows[p][k]
                        for k in ("J", "J_ci95", "S", "effort", "peak_input", "ise", "diverged", "n")
                    },
                    "symmetry_dJ": _sym(base.get("symmetry_J", {}).get(p)),
                }
                for p in BENCHMARK_BASELINES
                if p in rows
            }
            cases = {
                label: {
                    "J_zero": c["J_zero"],
                    "J_tuned": c["J_tuned"],
                    "seeds": c["seeds"],
                    "S": {r["policy"]: r["S"] for r in c["summary"]},
                }
                for label, c in base.get("cases", {}).items()
            }
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidParameterError(f"baselines: {bpath} lacks a field ({exc!r})") from None
        tasks[task_id] = {
            "definition_hash": definition_hash,
            "summary": task.summary,
            "version": task.version,
            "n_agents": task.n_agents,
            "steps": task.max_cycles,
            "dt": task.dt,
            "budget": task.budget,
            "paper_theory": task.paper_theory,
            "test_seeds": base["seeds"],
            "J_zero": j_zero,
            "J_tuned": j_tuned,
            "baselines": baselines,
            "sensitivity_S": base.get("sensitivity_S", {}),
            "cases": cases,
            "baselines_wall_s": float(base.get("wall_s", 0.0)),
        }
        for spath in sorted((root / task_id).glob("*/*/seed*/scores.json")):
            s = _read(spath, "scores", warn=True)
            if s is None:
                skipped.append(f"{spath} (unreadable)")
                continue
            try:
                run = _run_row(s, task_id, definition_hash, base, track_hashes, j_zero, j_tuned, cases, spath)
            except (KeyError, TypeError, ValueError) as exc:
                warnings.warn(f"skipped {spath}: lacks a field ({exc!r})", UserWarning, stacklevel=2)
                skipped.append(f"{spath} (a field is missing)")
                continue
            if isinstance(run, str):
                skipped.append(f"{spath} ({run})")
            else:
                runs.append(run)
    return {"tasks": tasks, "runs": runs, "skipped": skipped}


def _sym(d: dict[str, float] | None) -> dict[str, float] | None:
    if not d or "nominal" not in d:
        return None
    return {c: d[c] - d["nominal"] for c in SYMMETRY_CASES if c != "nominal" and c in d}


def _run_row(
    s: dict[str, Any],
    task_id: str,
    definition_hash: str,
    base: dict[str, Any],
    track_hashes: dict[str, str],
    j_zero: float,
    j_tuned: float,
    cases: dict[str, Any],
    path: Path,
) -> dict[str, Any] | str:
    if s.get("schema") != RUN_SCHEMA:
        return "another schema"
    if s["definition_hash"] != definition_hash or s["seeds"] != base["seeds"]:
        return "another task definition or test seeds"
    track = str(s["track"])
    if track != CEILING and s.get("track_hash") != track_hashes.get(track):
        return "another track definition"
    val = base["validation"]
    curve = [
        {"agent_steps": int(p["agent_steps"]), "wall_s": float(p["wall_s"]), "S": float(p["value"])}
        for p in s.get("curve", [])
    ]
    case_s = {
        label: float(normalised_score(c["J"], cases[label]["J_zero"], cases[label]["J_tuned"]))
        for label, c in s.get("cases", {}).items()
        if label in cases
    }
    return {
        "task": task_id,
        "track": track,
        "algo": str(s["algo"]),
        "framework": s.get("framework", ""),
        "seed": int(s["seed"]),
        "budget": int(s["budget"]),
        "track_budget": bool(s.get("track_budget", True)),
        "agent_steps": int(s["agent_steps"]),
        "train_wall_s": float(s["train_wall_s"]),
        "eval_wall_s": float(s.get("eval_wall_s", 0.0)),
        "J": float(s["J"]),
        "S": float(normalised_score(s["J"], j_zero, j_tuned)),
        **_episode_means(s["episodes"]),
        "curve": curve,
        "validation_n": int(val["n"]),
        "cases": case_s,
        "symmetry_dJ": _sym(s.get("symmetry_J")) or {},
        "policy": str(path.parent / s.get("policy", "policy")),
    }


def _interval(point: Any, ci: Any) -> dict[str, Any]:
    return {"point": float(point), "ci95": [float(ci[0]), float(ci[1])]}


def _by_task(runs: list[dict[str, Any]], key: str = "S") -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for r in runs:
        out.setdefault(r["task"], []).append(r[key])
    return out


def aggregates(data: dict[str, Any], suite: tuple[str, ...], reps: int) -> dict[str, Any]:
    """Per track and learner over the suite's tasks (module docstring); the ceiling rows under
    ``"ceiling"``, the baselines under ``"baselines"``."""
    out: dict[str, Any] = {}
    runs = [r for r in data["runs"] if r["task"] in suite and r["track_budget"]]
    for track in [*list_tracks(), CEILING]:
        entry: dict[str, Any] = {}
        for algo in LEARNERS:
            rs = [r for r in runs if r["track"] == track and r["algo"] == algo]
            if not rs:
                continue
            scores = _by_task(rs)
            ref = {t: [1.0] for t in scores}
            iqm_p, iqm_ci = agg.stratified_bootstrap(agg.iqm, scores, reps=reps)
            mean_p, mean_ci = agg.stratified_bootstrap(agg.mean_score, scores, reps=reps)
            poi_p, poi_ci = agg.stratified_bootstrap(agg.probability_of_improvement, scores, ref, reps=reps)
            entry[algo] = {
                "tasks": [t for t in suite if t in scores],
                "runs": len(rs),
                "IQM_S": _interval(iqm_p, iqm_ci),
                "mean_S": _interval(mean_p, mean_ci),
                f"P_improvement_vs_{REFERENCE}": _interval(poi_p, poi_ci),
                "curve": _curve(rs, reps=min(reps, CURVE_REPS)),
                "profile": agg.score_distribution(scores, TAUS).tolist(),
            }
        if entry:
            out[track] = entry
    base: dict[str, Any] = {}
    for p in BENCHMARK_BASELINES:
        scores = {
            t: [v["baselines"][p]["S"]]
            for t, v in data["tasks"].items()
            if t in suite and p in v["baselines"]
        }
        if scores:
            base[p] = {
                "tasks": list(scores),
                "IQM_S": {"point": agg.iqm(scores)},
                "mean_S": {"point": agg.mean_score(scores)},
                "profile": agg.score_distribution(scores, TAUS).tolist(),
            }
    out["baselines"] = base
    return out


def _curve(runs: list[dict[str, Any]], reps: int) -> dict[str, Any] | None:
    """IQM of validation ``S`` at each curve point (by index: the same fraction of every task's
    budget) over the runs that recorded it, with stratified-bootstrap intervals."""
    length = min((len(r["curve"]) for r in runs), default=0)
    if length == 0:
        return None
    fractions, iqm, lo, hi = [], [], [], []
    for k in range(length):
        scores: dict[str, list[float]] = {}
        for r in runs:
            scores.setdefault(r["task"], []).append(r["curve"][k]["S"])
        fractions.append(float(np.mean([r["curve"][k]["agent_steps"] / r["budget"] for r in runs])))
        p, ci = agg.stratified_bootstrap(agg.iqm, scores, reps=reps)
        iqm.append(float(p))
        lo.append(float(ci[0]))
        hi.append(float(ci[1]))
    return {"fractions": fractions, "IQM": iqm, "ci95": [lo, hi]}


def compute_summary(data: dict[str, Any], results: str | Path) -> dict[str, Any]:
    train = sum(r["train_wall_s"] for r in data["runs"])
    evals = sum(r["eval_wall_s"] for r in data["runs"]) + sum(
        t["baselines_wall_s"] for t in data["tasks"].values()
    )
    log = runs_root(results) / "invocations.jsonl"
    spans: dict[str, tuple[float, float]] = {}
    if log.is_file():
        for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
                start, end = float(rec["start"]), rec.get("end")
            except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
                continue  # (a line cut short by a killed run)
            key = str(rec.get("id", start))
            if end is not None:
                spans[key] = (start, float(end))
            else:
                spans.setdefault(key, (start, start))
    return {
        "train_wall_s_total": train,
        "eval_wall_s_total": evals,
        "run_elapsed_s": sum(b - a for a, b in spans.values()),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.python_implementation()} "
        f"{platform.python_version()}",
    }


def build(results: str | Path, reps: int) -> dict[str, dict[str, Any]]:
    """The content of every ``RESULTS/v<k>.json``, by suite."""
    data = collect(results)
    if not data["tasks"]:
        raise InvalidParameterError(
            f"--results: no task baselines under {runs_root(results)}; run consensus-benchmark run first"
        )
    comp = compute_summary(data, results)
    out = {}
    for suite, ids in SUITES.items():
        if not any(t in data["tasks"] for t in ids):
            continue
        out[suite] = {
            "schema": RESULTS_SCHEMA,
            "suite": suite,
            "task_ids": list(ids),
            "metric": "J = mean over the K steps of log10(1e-4 + min(RMS_i |x_i - mean(x0)| / s0, "
            "1e3)); S = (J_zero - J) / (J_zero - J_adaptive-tuned)",
            "tasks": {t: v for t, v in data["tasks"].items() if t in ids},
            "tracks": {
                t: {
                    "budget_factor": get_track(t).budget_factor,
                    "curve_points": get_track(t).curve_points,
                    "definition_hash": get_track(t).definition_hash(),
                }
                for t in list_tracks()
            },
            "runs": [r for r in data["runs"] if r["task"] in ids],
            "skipped": data["skipped"],
            "aggregate": aggregates(data, ids, reps),
            "compute": comp,
        }
    return out


# ---------------------------------------------------------------------------- figures
def plot_curves(res: dict[str, Any], path: Path) -> Path:
    """The learning curves: IQM of validation ``S`` against the fraction of the budget, per track."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tracks = [t for t in list_tracks() if t in res["aggregate"]]
    fig, axes = plt.subplots(
        1, max(1, len(tracks)), figsize=(6.0 * max(1, len(tracks)), 4.0), dpi=110, squeeze=False
    )
    for ax, track in zip(axes[0], tracks, strict=False):
        for algo, a in res["aggregate"][track].items():
            c = a.get("curve")
            if not c:
                continue
            f = np.asarray(c["fractions"]) * get_track(track).budget_factor * 200_000
            (line,) = ax.plot(f, c["IQM"], marker="o", ms=3, label=algo)
            ax.fill_between(f, c["ci95"][0], c["ci95"][1], alpha=0.2, color=line.get_color())
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_xlabel("agent-steps (on the 200k-budget tasks)")
        ax.set_ylabel("IQM of validation S")
        ax.set_title(f"{track} ({res['suite']} tasks)")
        ax.legend(fontsize=8)
    return _save_figure(fig, path)


def _save_figure(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_profile(res: dict[str, Any], path: Path) -> Path:
    """The score distributions (fraction of runs with ``S > tau``) of every learner and baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
    for track, entry in res["aggregate"].items():
        for name, a in entry.items():
            if name == "zero" or "profile" not in a:
                continue
            label = name if track == "baselines" else f"{name} ({track})"
            ax.step(TAUS, a["profile"], "--" if track == "baselines" else "-", where="post", label=label)
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("normalised score S  (0 = zero input, 1 = adaptive-tuned)")
    ax.set_ylabel("fraction of runs with S > tau")
    ax.set_title(f"score distributions ({res['suite']} tasks, test seeds)")
    ax.legend(fontsize=6)
    return _save_figure(fig, path)


# ---------------------------------------------------------------------------- the page
def _ci(entry: dict[str, Any] | None) -> str:
    if not entry:
        return "-"
    if "ci95" not in entry:
        return f"{entry['point']:.2f}"
    lo, hi = entry["ci95"]
    return f"{entry['point']:.2f} [{lo:.2f}, {hi:.2f}]"


def _g(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3g}"


def markdown(results: dict[str, dict[str, Any]], figures: dict[str, str], results_dir: str,
             reps: int = agg.DEFAULT_REPS) -> str:
    """The results page."""
    main = results.get("v2") or next(iter(results.values()))
    lines = [
        "# Results",
        "",
        "Learned policies and classical controllers on the benchmark's tasks (`consensus-benchmark "
        "list`), "
        "produced by the `consensus-benchmark run` commands under [Reproducing](#reproducing) and "
        f"`consensus-benchmark report` (every number below is read from `{results_dir}/runs`; also in "
        f"`{results_dir}/v1.json` and `{results_dir}/v2.json`).",
        "",
        "* **Primary metric** `J` (lower is better): the mean over the episode's K steps of "
        "`log10(1e-4 + min(RMS_i |x_i(t_k) - mean(x(0))| / s0, 1e3))`, `s0 = RMS_i |x_i(0) - "
        "mean(x(0))|`; "
        "a diverged episode holds its last (capped) term to the end.",
        "* **Normalised score** `S = (J_zero - J) / (J_zero - J_adaptive-tuned)` on the task's test "
        "seeds: "
        "0 = zero input, 1 = the tuned paper controller (`adaptive-tuned`), > 1 beats it. The "
        "privileged "
        "oracle (it reads the true coefficients and link states) is a reference, not a ceiling.",
        "* **What `J` does not price**, beside it for every row: `effort` = `int mean_i u_i^2 dt / "
        "s0^2`, "
        "`peak` = `max |u_i| / s0`, `ISE` = `int mean_i (x_i - mean(x0))^2 dt / s0^2` (means over the "
        "test seeds) and the diverged episodes.",
        "* **Tracks**: the *sample-efficiency* track trains at the v1 budget (200k agent-steps; 300k on "
        "100 agents), the *large-budget* track at 20x (4M; 6M). Every learned run records validation "
        "`S` "
        "(32 validation seeds) at 10 log-spaced points: the learning curves tell a hard task from a "
        "starved learner.",
        "* **Interface ceilings**: `clone-adaptive-tuned` and `clone-fixed-gain-tuned` are the "
        "learners' "
        "own policy class (the native learner's MLP, its observations and action mapping) fitted by "
        "behaviour cloning to the tuned controllers (DAgger for the stateless fixed gain). A learner "
        "below "
        "them has an optimisation gap (the class can represent more); a ceiling below 1 is the price of "
        "the interface itself (a memoryless local policy cannot carry the adaptive law's estimates). "
        "`clone-adaptive-tuned` learns from the expert's own trajectories only (its estimates depend "
        "on the path it drove), so on an open-loop-unstable plant (`Ring10Sat`) its small errors "
        "compound; the DAgger-fitted `clone-fixed-gain-tuned` is the ceiling to read there.",
        "* **Aggregates** (Agarwal et al. 2021): IQM and mean of `S` over all (task, seed) runs with "
        "stratified-bootstrap 95% intervals, and the probability that a run beats `adaptive-tuned`.",
        "",
    ]
    lines += _tasks_table(results)
    for suite_name in ("v2", "v1"):
        res = results.get(suite_name)
        if res is None:
            continue
        lines += [
            f"## Benchmark {suite_name}: aggregate normalised score",
            "",
            f"Tasks: {', '.join(res['task_ids'])}.",
            "",
            "| track | policy | tasks | runs | IQM of S | mean of S | P(S > adaptive-tuned) |",
            "|---|---|---|---|---|---|---|",
        ]
        for track, entry in res["aggregate"].items():
            for name, a in entry.items():
                poi = a.get(f"P_improvement_vs_{REFERENCE}")
                runs = a.get("runs", len(a["tasks"]))
                lines.append(
                    f"| {track} | {name} | {len(a['tasks'])} | {runs} | {_ci(a['IQM_S'])} | "
                    f"{_ci(a['mean_S'])} | {_ci(poi)} |"
                )
        lines += [
            "",
            "Learners: 95% stratified-bootstrap intervals over training seeds; baselines are "
            "deterministic (one value per task).",
            "",
        ]
        if suite_name in figures:
            lines += [f"![learning curves]({figures[suite_name]})", ""]
    lines += _per_task(main)
    lines += _ceiling_gaps(main)
    lines += _sensitivity(main)
    lines += _cases(main)
    lines += _beyond_paper(main, reps)
    lines += _losses(main)
    lines += _symmetry(main)
    return "\n".join(lines)


def _tasks_table(results: dict[str, dict[str, Any]]) -> list[str]:
    tasks: dict[str, Any] = {}
    for res in results.values():
        tasks.update(res["tasks"])
    out = [
        "## Tasks",
        "",
        "| task | n | steps x dt | budget (agent-steps) | paper's theory | what makes it hard |",
        "|---|---|---|---|---|---|",
    ]
    for tid in list_tasks():
        t = tasks.get(tid)
        if t is None:
            continue
        out.append(
            f"| {tid} | {t['n_agents']} | {t['steps']} x {t['dt']:g} s | {t['budget']:,} | "
            f"{'applies' if t['paper_theory'] else 'does not apply'} | {t['summary']} |"
        )
    out += [
        "",
        "Why the v2 tasks exist: `Ring10Sat-v1`'s scale-free action `u_i = min(10 s_i, u_max) a_i` means a "
        "different force on every instance where `u_max` binds and its learner cannot observe `s_i`, and "
        "8 of "
        "its 64 test instances diverge under every controller, the oracle included. `Ring10Sat-v2` "
        "observes "
        "plain values, acts with the actuator's range (`u = u_max a`) and draws initial states every "
        "classical controller keeps bounded. `SmallWorldScale-v2` tests a policy trained on 20 agents "
        "unchanged on 1,000 and 10,000. Both tune the classical baselines inside the sampled-data stable "
        "range `k < 2 / dt` (v1's `fixed-gain-tuned` sits at `k = 39.8`, just below `2 / dt = 40`: see "
        "[the sensitivity table](#sensitivity-of-the-tuned-gains)). The v1 tasks keep their definitions "
        "and hashes.",
        "",
    ]
    return out


def _per_task(res: dict[str, Any]) -> list[str]:
    out = [
        "## Per task",
        "",
        "Mean over the test seeds (learners: mean over training seeds; `S` with the "
        "[min, max] of the runs). Effort columns: see above.",
        "",
    ]
    for tid, t in res["tasks"].items():
        out += [
            f"### {tid}",
            "",
            "| policy | S | J | effort | peak | ISE | diverged |",
            "|---|---|---|---|---|---|---|",
        ]
        for p, b in t["baselines"].items():
            out.append(
                f"| {p} | {b['S']:.2f} | {b['J']:.2f} | {_g(b['effort'])} | {_g(b['peak_input'])} | "
                f"{_g(b['ise'])} | {b['diverged']}/{b['n']} |"
            )
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in res["runs"]:
            if r["task"] == tid and r["track_budget"]:
                groups.setdefault((r["track"], r["algo"]), []).append(r)
        for (track, algo), rs in sorted(groups.items()):
            s = np.array([r["S"] for r in rs])
            mean = {k: float(np.nanmean([r[k] for r in rs])) for k in (*EFFORT_KEYS, "J")}
            div = sum(r["diverged"] for r in rs)
            n = len(rs) * len(range(*t["test_seeds"]))
            out.append(
                f"| {algo} ({track}, {len(rs)} seeds) | {s.mean():.2f} [{s.min():.2f}, {s.max():.2f}] | "
                f"{mean['J']:.2f} | {_g(mean['effort'])} | {_g(mean['peak_input'])} | "
                f"{_g(mean['ise'])} | "
                f"{div}/{n} |"
            )
        out.append("")
    return out


def _mean_s(res: dict[str, Any], tid: str, track: str, algo: str) -> float | None:
    s = [
        r["S"]
        for r in res["runs"]
        if r["task"] == tid and r["track"] == track and r["algo"] == algo and r["track_budget"]
    ]
    return float(np.mean(s)) if s else None


def _ceiling_gaps(res: dict[str, Any]) -> list[str]:
    learned = sorted({(r["track"], r["algo"]) for r in res["runs"] if r["track"] != CEILING})
    if not any(r["track"] == CEILING for r in res["runs"]):
        return []
    out = [
        "## Interface ceilings and the gaps to them",
        "",
        "Mean `S` of the cloned controllers (the learners' own policy class) and, for each learner, its "
        "gap "
        "to the better clone (`ceiling - learner`; positive: the class can represent more than the "
        "learner "
        "found).",
        "",
        "| task | "
        + " | ".join(CLONE_LEARNERS)
        + " | "
        + " | ".join(f"gap {a} ({t})" for t, a in learned)
        + " |",
        "|---|" + "---|" * (len(CLONE_LEARNERS) + len(learned)),
    ]
    for tid in res["tasks"]:
        ceil = [_mean_s(res, tid, CEILING, c) for c in CLONE_LEARNERS]
        best = max((c for c in ceil if c is not None), default=None)
        cells = [_g(c) for c in ceil]
        for track, algo in learned:
            m = _mean_s(res, tid, track, algo)
            cells.append("-" if m is None or best is None else f"{best - m:+.2f}")
        out.append(f"| {tid} | " + " | ".join(cells) + " |")
    return [*out, ""]


def _sensitivity(res: dict[str, Any]) -> list[str]:
    out = [
        "## Sensitivity of the tuned gains",
        "",
        "`S` of each tuned baseline with its gain `k` times 0.9 and 1.1 (the other tuned values kept): a "
        "tuned "
        "value on a cliff shows here.",
        "",
        "| task | fixed-gain-tuned k x0.9 | x1.1 | adaptive-tuned k x0.9 | x1.1 |",
        "|---|---|---|---|---|",
    ]
    for tid, t in res["tasks"].items():
        s = t.get("sensitivity_S", {})
        f, a = s.get("fixed-gain-tuned", {}), s.get(REFERENCE, {})
        out.append(
            f"| {tid} | {_g(f.get('0.9'))} | {_g(f.get('1.1'))} | {_g(a.get('0.9'))} | {_g(a.get('1.1'))} |"
        )
    return [*out, ""]


def _cases(res: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for tid, t in res["tasks"].items():
        if not t["cases"]:
            continue
        order = [c.label for c in get_task(tid).test_cases] if tid in list_tasks() else []
        labels = sorted(t["cases"], key=lambda c: order.index(c) if c in order else len(order))
        out += [
            f"## Scale transfer: {tid}",
            "",
            "`S` on each test case (its own zero-input and `adaptive-tuned` references), the policies "
            "trained "
            "on the first case's graph and used unchanged on the others.",
            "",
            "| policy | " + " | ".join(labels) + " |",
            "|---|" + "---|" * len(labels),
        ]
        for p in BENCHMARK_BASELINES:
            out.append(f"| {p} | " + " | ".join(_g(t["cases"][c]["S"].get(p)) for c in labels) + " |")
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in res["runs"]:
            if r["task"] == tid and r["track_budget"]:
                groups.setdefault((r["track"], r["algo"]), []).append(r)
        for (track, algo), rs in sorted(groups.items()):
            cells = [
                _g(
                    float(np.mean([r["cases"][c] for r in rs if c in r["cases"]]))
                    if any(c in r["cases"] for r in rs)
                    else None
                )
                for c in labels
            ]
            out.append(f"| {algo} ({track}, {len(rs)} seeds) | " + " | ".join(cells) + " |")
        out.append("")
    return out


def _beyond_paper(res: dict[str, Any], reps: int) -> list[str]:
    """Per beyond-paper task and learner: mean ``S`` over training seeds with its 95% bootstrap
    interval, and whether the interval lies above 1 (a verdict only with the track's seeds)."""
    tasks = [tid for tid, t in res["tasks"].items() if not t["paper_theory"]]
    groups: dict[tuple[str, str, str], list[float]] = {}
    for r in res["runs"]:
        if r["task"] in tasks and r["track"] != CEILING and r["track_budget"]:
            groups.setdefault((r["task"], r["track"], r["algo"]), []).append(float(r["S"]))
    if not groups:
        return []
    out = [
        "## Beating the tuned controller where the theory breaks",
        "",
        "Mean `S` over training seeds on the tasks beyond the paper's theory, with its 95% bootstrap "
        "interval; a row beats `adaptive-tuned` when the whole interval lies above 1 (judged only with "
        "the track's training seeds).",
        "",
        "| task | learner (track) | seeds | mean S | 95% interval | above 1 |",
        "|---|---|---|---|---|---|",
    ]
    above: set[str] = set()
    for (tid, track, algo), s in sorted(groups.items(), key=lambda kv: (tasks.index(kv[0][0]), kv[0][1:])):
        point, ci = agg.stratified_bootstrap(agg.mean_score, {tid: np.asarray(s)}, reps=reps)
        needed = get_track(track).training_seeds
        full = len(s) >= needed
        verdict = ("yes" if ci[0] > 1.0 else "no") if full else f"({needed} seeds needed)"
        if full and ci[0] > 1.0:
            above.add(tid)
        out.append(f"| {tid} | {algo} ({track}) | {len(s)} | {float(point):.3f} | "
                   f"[{ci[0]:.3f}, {ci[1]:.3f}] | {verdict} |")
    out += [
        "",
        f"Beyond-paper tasks where a learned row's interval lies above 1: {', '.join(sorted(above))}."
        if above
        else "No learned row has its interval above 1 on a beyond-paper task.",
        "",
    ]
    return out


def _losses(res: dict[str, Any]) -> list[str]:
    runs = [r for r in res["runs"] if r["track"] != CEILING and r["track_budget"]]
    if not runs:
        return []
    beat = [r for r in runs if r["S"] > 1.0]
    out = [
        "## Where learned policies lose",
        "",
        f"{len(beat)} of {len(runs)} learned runs beat `adaptive-tuned` (S > 1).",
    ]
    below = []
    for tid, t in res["tasks"].items():
        untuned = min(t["baselines"][p]["S"] for p in ("fixed-gain", "adaptive") if p in t["baselines"])
        for track, algo in sorted({(r["track"], r["algo"]) for r in runs if r["task"] == tid}):
            m = _mean_s(res, tid, track, algo)
            if m is not None and m < untuned:
                below.append(f"{algo} ({track}) on {tid}")
    if below:
        out += [
            "",
            "Below both untuned classical controllers (`fixed-gain`, `adaptive`; mean S): "
            + ", ".join(below)
            + ".",
        ]
    return [*out, ""]


def _symmetry(res: dict[str, Any]) -> list[str]:
    cases = [c for c in SYMMETRY_CASES if c != "nominal"]
    out = [
        "## Symmetry split",
        "",
        "Change of the mean `J` on the test seeds when every initial state is negated, shifted by one "
        "width of "
        "its range, or scaled 10x (`|dJ| < log10 2 = 0.30` is within a factor 2 of error). With "
        "scale-free "
        "observations and actions, scaling is an exact symmetry of any policy wherever `u_max` and the "
        "noise "
        "do not set a scale; a shift is not a symmetry of the plant, so it tests how well a policy "
        "compensates "
        "it.",
        "",
        "| task | policy | " + " | ".join(f"dJ {c}" for c in cases) + " |",
        "|---|---|" + "---|" * len(cases),
    ]
    for tid, t in res["tasks"].items():
        for p in ("adaptive", REFERENCE):
            d = (t["baselines"].get(p) or {}).get("symmetry_dJ")
            if d:
                out.append(f"| {tid} | {p} | " + " | ".join(f"{d[c]:+.2f}" for c in cases) + " |")
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in res["runs"]:
            if r["task"] == tid and r["symmetry_dJ"] and r["track_budget"]:
                groups.setdefault((r["track"], r["algo"]), []).append(r)
        for (track, algo), rs in sorted(groups.items()):
            vals = [np.mean([r["symmetry_dJ"][c] for r in rs]) for c in cases]
            out.append(
                f"| {tid} | {algo} ({track}, mean of {len(rs)}) | "
                + " | ".join(f"{v:+.2f}" for v in vals)
                + " |"
            )
    return [*out, ""]


#: The results page keeps what follows this line as it is (hand-written sections: reproducing, notes).
KEEP_MARKER = "<!-- consensus-benchmark report writes the page above this line and keeps what follows -->"


def report(args: Any) -> list[Path]:
    """Write the JSON files, the figures and the page; returns their paths."""
    results = build(args.results, args.reps)
    page = Path(args.docs) if args.docs else Path(args.results) / "results.md"
    fig_dir = Path(args.figures) if args.figures else page.parent / "figures"
    written: list[Path] = []
    for suite, res in results.items():
        written.append(write_json(Path(args.results) / f"{suite}.json", res))
    figures: dict[str, str] = {}
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print(
            "consensus-benchmark report: matplotlib is not installed: no figures (pip install "
            "'consensus_env[plot]')",
            file=sys.stderr,
        )
    else:
        for suite, res in results.items():
            if any(
                a.get("curve") for e in res["aggregate"].values() for a in e.values() if isinstance(a, dict)
            ):
                fig = plot_curves(res, fig_dir / f"{suite}-learning-curves.png")
                written.append(fig)
                figures[suite] = os.path.relpath(fig, page.parent)
            written.append(plot_profile(res, fig_dir / f"{suite}-score-profile.png"))
    kept = ""
    if page.is_file():
        old = page.read_text(encoding="utf-8", errors="replace")
        if KEEP_MARKER in old:
            kept = old.split(KEEP_MARKER, 1)[1]
    write_text(page, markdown(results, figures, args.results, args.reps) + "\n" + KEEP_MARKER + kept)
    written.append(page)
    return written
