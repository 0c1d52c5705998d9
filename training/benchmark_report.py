"""``consensus-benchmark report``: ``docs/results.md``, ``results/v1.json`` and the
performance-profile figure from the runs under ``results/runs`` (:mod:`training.benchmark`).

Scores: a run's ``J`` is its mean primary metric over the task's test seeds; its normalised
score ``S = (J_zero - J) / (J_zero - J_adaptive-tuned)`` uses the baselines' ``J`` on the same
seeds. Per algorithm: ``S`` of every (task, seed) run; the IQM and the mean over runs and tasks
with stratified-bootstrap 95% intervals, the probability of improvement over
``adaptive-tuned`` (whose ``S`` is 1 on every task by definition) and the score distribution
(the fraction of runs with ``S > tau``), all from :mod:`consensus_env.benchmark.aggregate`.

Adding rows (any framework, e.g. TorchRL / BenchMARL learners): write one
``runs/<task>/<algo>/seed<k>/scores.json`` per run with at least::

    {"schema": "consensus_env-benchmark-run/1", "task": "<task id>", "definition_hash": "<the task's>",
     "algo": "<name>", "framework": "<name>", "seed": <int>, "budget": <agent-steps>,
     "agent_steps": <int>, "train_wall_s": <float>, "split": "test", "seeds": [<start>, <stop>],
     "J": <mean primary metric over the test seeds>, "episodes": {"primary": [<J per seed>, ...]},
     "symmetry_J": {"nominal": <J>, "negated": <J>, "shifted": <J>, "scaled-10x": <J>}}

(``symmetry_J`` optional), then run ``consensus-benchmark report``. ``J`` must come from the
task's env (``task.make_env_kwargs()``) on its test seeds (``task.seeds("test")``), one episode
per seed, each scored with :func:`consensus_env.metrics.log_consensus_error`
(:func:`consensus_env.benchmark.run_episodes` does this for any ``predict``-style policy). Runs
whose task hash or seeds differ from the task's are left out (and listed).

``results/v1.json`` (``schema: consensus_env-benchmark-results/1``): ``tasks`` (per task its
definition, ``J_zero``, ``J_tuned`` and the baselines' scores), ``runs`` (every run's ``J``,
``S``, budget, wall time, symmetry ``dJ``), ``aggregate`` (per algorithm and baseline: ``IQM_S``,
``mean_S`` and ``P_improvement`` as ``{"point", "ci95": [low, high]}``), ``profile`` (``taus`` and
per algorithm the fraction of runs with ``S > tau`` and its interval) and ``compute`` (wall times).
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from baselines.tuned import BENCHMARK_BASELINES
from consensus_env.benchmark import SYMMETRY_CASES, get_task, list_tasks, normalised_score
from consensus_env.benchmark import aggregate as agg
from consensus_env.errors import InvalidParameterError
from training.files import write_json, write_text
from training.task_runs import REFERENCE

RESULTS_SCHEMA = "consensus_env-benchmark-results/1"
#: ``docs/results.md`` below this line is kept as it is (pages about other results).
KEEP_MARKER = "<!-- consensus-benchmark report writes the page above this line and keeps what follows -->"
TAUS = np.round(np.linspace(-0.5, 1.5, 81), 6)
#: The classical policies, in the report's order.
BASELINE_ORDER = BENCHMARK_BASELINES


def _load(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    return data


def collect(results: str | Path) -> dict[str, Any]:
    """Every task's baselines and every valid run under ``results/runs``; ``skipped`` lists the rest."""
    root = Path(results) / "runs"
    tasks: dict[str, Any] = {}
    runs: list[dict[str, Any]] = []
    skipped: list[str] = []
    for task_id in list_tasks():
        task = get_task(task_id)
        bpath = root / task_id / "baselines.json"
        if not bpath.is_file():
            continue
        base = _load(bpath)
        definition_hash = task.definition_hash()
        if base.get("definition_hash") != definition_hash:
            skipped.append(f"{bpath} (task definition changed)")
            continue
        by = {row["policy"]: row for row in base["summary"]}
        j_zero, j_tuned = float(base["J_zero"]), float(base["J_tuned"])
        baselines = {}
        for p in BASELINE_ORDER:
            if p in by:
                row = by[p]
                baselines[p] = {"J": row["J"], "J_ci95": row["J_ci95"], "S": row["S"],
                                "final_error_median": row["final_error"], "ise_mean": row["ise"],
                                "diverged": row["diverged"], "n": row["n"],
                                "symmetry_dJ": row.get("symmetry_dJ")}
        tasks[task_id] = {"definition_hash": definition_hash, "summary": task.summary,
                          "n_agents": task.n_agents, "steps": task.max_cycles, "dt": task.dt,
                          "budget": task.budget, "paper_theory": task.paper_theory,
                          "test_seeds": base["seeds"], "J_zero": j_zero, "J_tuned": j_tuned,
                          "baselines": baselines, "baselines_wall_s": base.get("wall_s", 0.0)}
        for spath in sorted((root / task_id).glob("*/seed*/scores.json")):
            s = _load(spath)
            if s.get("definition_hash") != definition_hash or s.get("seeds") != base["seeds"]:
                skipped.append(f"{spath} (other task definition or test seeds)")
                continue
            sym = s.get("symmetry_J") or {}
            runs.append({"task": task_id, "algo": s["algo"], "framework": s.get("framework", ""),
                         "seed": int(s["seed"]), "budget": int(s["budget"]),
                         "agent_steps": int(s["agent_steps"]), "full_budget": int(s["budget"]) == task.budget,
                         "train_wall_s": float(s["train_wall_s"]),
                         "eval_wall_s": float(s.get("eval_wall_s", 0.0)), "J": float(s["J"]),
                         "S": float(normalised_score(s["J"], j_zero, j_tuned)),
                         "diverged": int(np.sum(s["episodes"].get("diverged", []))),
                         "symmetry_dJ": {c: sym[c] - sym["nominal"] for c in SYMMETRY_CASES
                                         if c != "nominal" and c in sym and "nominal" in sym}})
    return {"tasks": tasks, "runs": runs, "skipped": skipped}


def _interval(point: Any, ci: Any) -> dict[str, Any]:
    return {"point": float(point), "ci95": [float(ci[0]), float(ci[1])]}


def aggregates(data: dict[str, Any], reps: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per algorithm and baseline: IQM and mean of ``S`` (and ``P(S > adaptive-tuned)``) with
    intervals; the score distributions over :data:`TAUS`."""
    out: dict[str, Any] = {}
    profile: dict[str, Any] = {"taus": TAUS.tolist()}
    algos = sorted({r["algo"] for r in data["runs"]})
    for algo in algos:
        scores: dict[str, list[float]] = {}
        for r in data["runs"]:
            if r["algo"] == algo:
                scores.setdefault(r["task"], []).append(r["S"])
        reference = {t: [1.0] for t in scores}
        iqm_p, iqm_ci = agg.stratified_bootstrap(agg.iqm, scores, reps=reps)
        mean_p, mean_ci = agg.stratified_bootstrap(agg.mean_score, scores, reps=reps)
        poi_p, poi_ci = agg.stratified_bootstrap(agg.probability_of_improvement, scores, reference, reps=reps)
        prof_p, prof_ci = agg.stratified_bootstrap(lambda s: agg.score_distribution(s, TAUS), scores,
                                                   reps=reps)
        out[algo] = {"tasks": sorted(scores, key=list_tasks().index),
                     "runs": int(sum(len(v) for v in scores.values())),
                     "IQM_S": _interval(iqm_p, iqm_ci), "mean_S": _interval(mean_p, mean_ci),
                     f"P_improvement_vs_{REFERENCE}": _interval(poi_p, poi_ci)}
        profile[algo] = {"fraction": prof_p.tolist(), "ci95": prof_ci.tolist()}
    for p in BASELINE_ORDER:
        scores = {t: [v["baselines"][p]["S"]] for t, v in data["tasks"].items() if p in v["baselines"]}
        if scores:
            out[p] = {"tasks": list(scores), "runs": len(scores), "IQM_S": {"point": agg.iqm(scores)},
                      "mean_S": {"point": agg.mean_score(scores)}}
            profile[p] = {"fraction": agg.score_distribution(scores, TAUS).tolist()}
    return out, profile


def compute_summary(data: dict[str, Any], results: str | Path) -> dict[str, Any]:
    train = sum(r["train_wall_s"] for r in data["runs"])
    evals = (sum(r["eval_wall_s"] for r in data["runs"])
             + sum(t["baselines_wall_s"] for t in data["tasks"].values()))
    log = Path(results) / "runs" / "invocations.jsonl"
    elapsed = 0.0
    if log.is_file():
        for line in log.read_text(encoding="utf-8").splitlines():
            if line.strip():
                rec = json.loads(line)
                elapsed += float(rec["end"]) - float(rec["start"])
    return {"train_wall_s_total": train, "eval_wall_s_total": evals, "run_elapsed_s": elapsed,
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.python_implementation()} "
                       f"{platform.python_version()}"}


def build(results: str | Path, reps: int) -> dict[str, Any]:
    """The content of ``results/v1.json``."""
    data = collect(results)
    if not data["tasks"]:
        raise InvalidParameterError(f"--results: no task baselines under {Path(results) / 'runs'}; "
                                    "run consensus-benchmark run first")
    aggregate, profile = aggregates(data, reps)
    return {"schema": RESULTS_SCHEMA, "benchmark": "v1",
            "metric": "J = mean over the K steps of log10(1e-4 + min(RMS_i |x_i - mean(x0)| / s0, 1e3)); "
                      "S = (J_zero - J) / (J_zero - J_adaptive-tuned)",
            "tasks": data["tasks"], "runs": data["runs"], "skipped": data["skipped"],
            "aggregate": aggregate, "profile": profile, "compute": compute_summary(data, results)}


def plot_profile(res: dict[str, Any], path: str | Path) -> Path:
    """The performance profile (score distribution of ``S``) with 95% bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prof = res["profile"]
    taus = np.asarray(prof["taus"])
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for name, entry in prof.items():
        if name in ("taus", "zero"):
            continue
        frac = np.asarray(entry["fraction"])
        style = "-" if "ci95" in entry else "--"
        (line,) = ax.step(taus, frac, style, where="post", label=name)
        if "ci95" in entry:
            lo, hi = np.asarray(entry["ci95"])
            ax.fill_between(taus, lo, hi, step="post", alpha=0.2, color=line.get_color())
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("normalised score S  (0 = zero input, 1 = adaptive-tuned)")
    ax.set_ylabel("fraction of runs with S > tau")
    ax.set_title("consensus_env benchmark v1: score distributions")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _ci(entry: dict[str, Any]) -> str:
    if "ci95" not in entry:
        return f"{entry['point']:.2f}"
    lo, hi = entry["ci95"]
    return f"{entry['point']:.2f} [{lo:.2f}, {hi:.2f}]"


def markdown(res: dict[str, Any], figure: str | None, results: str) -> str:
    """``docs/results.md``."""
    tasks, runs, aggr, comp = res["tasks"], res["runs"], res["aggregate"], res["compute"]
    algos = [a for a in aggr if a not in BASELINE_ORDER]
    lines = ["# Results", "",
             "## Benchmark v1", "",
             "Learned policies and classical controllers on the frozen v1 tasks "
             "(`consensus-benchmark list`), produced by `consensus-benchmark run` and "
             f"`consensus-benchmark report` (the numbers below are read from `{results}/runs`, and also in "
             f"`{results}/v1.json`).", "",
             "* **Primary metric** `J` (lower is better): the mean over the episode's K steps of "
             "`log10(1e-4 + min(RMS_i |x_i(t_k) - mean(x(0))| / s0, 1e3))`, "
             "`s0 = RMS_i |x_i(0) - mean(x(0))|`; a diverged episode holds its last (capped) term to the "
             "end. Scale-free: `J` is the same for `x` and `c x + b`.",
             "* **Normalised score** `S = (J_zero - J) / (J_zero - J_adaptive-tuned)` on the task's test "
             "seeds: 0 = zero input, 1 = the tuned paper controller (`adaptive-tuned`), > 1 beats it. The "
             "privileged oracle (it reads the true coefficients and link states) is a reference, not a "
             "ceiling.",
             "* **Reward**: `\"log_error\"`, whose undiscounted return is `-K J` (tested), so the learners "
             "optimise the reported metric (discounted, `gamma = 0.99`).",
             "* **Aggregates** (Agarwal et al. 2021): IQM and mean of `S` over all (task, seed) runs with "
             "stratified-bootstrap 95% intervals, the probability that a run beats `adaptive-tuned` "
             "(`S > 1`), and the score distribution (figure).", ""]
    lines += ["### Tasks", "",
              "| task | n | steps x dt | budget (agent-steps) | paper's theory | what makes it hard |",
              "|---|---|---|---|---|---|"]
    for tid, t in tasks.items():
        lines.append(f"| {tid} | {t['n_agents']} | {t['steps']} x {t['dt']:g} s | {t['budget']:,} | "
                     f"{'applies' if t['paper_theory'] else 'does not apply'} | {t['summary']} |")
    lines += ["", "### Aggregate normalised score", "",
              "| policy | tasks | runs | IQM of S | mean of S | P(S > adaptive-tuned) |",
              "|---|---|---|---|---|---|"]
    for name, a in aggr.items():
        poi = a.get(f"P_improvement_vs_{REFERENCE}")
        lines.append(f"| {name} | {len(a['tasks'])} | {a['runs']} | {_ci(a['IQM_S'])} | {_ci(a['mean_S'])} | "
                     f"{_ci(poi) if poi else '-'} |")
    lines += ["", "Learners: 95% stratified-bootstrap intervals over training seeds; baselines are "
              "deterministic (one value per task; `adaptive-tuned` is 1 by definition).", ""]
    if figure:
        lines += [f"![score distributions]({figure})", ""]
    lines += ["### Per task", "", "Mean `J` over the test seeds (learners: mean over training seeds, "
              "[min, max] of the runs) and `S`.", ""]
    head = ["task", *BASELINE_ORDER, *algos]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for tid, t in tasks.items():
        cells = [tid]
        for p in BASELINE_ORDER:
            b = t["baselines"].get(p)
            cells.append("-" if b is None else f"{b['J']:.2f} (S {b['S']:.2f})")
        for algo in algos:
            rs = [r for r in runs if r["task"] == tid and r["algo"] == algo]
            if not rs:
                cells.append("-")
                continue
            s = np.array([r["S"] for r in rs])
            j = np.array([r["J"] for r in rs])
            cells.append(f"{j.mean():.2f} (S {s.mean():.2f} [{s.min():.2f}, {s.max():.2f}], {len(rs)} seeds)")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "### Where learned policies lose", ""]
    lines += _losses(tasks, runs, algos)
    lines += ["", "### Symmetry split", "",
              "Change of the mean `J` on the test seeds when every initial state is negated, shifted by one "
              "width of its range, or scaled 10x (against the nominal range; `|dJ| < log10 2 = 0.30` is "
              "within a factor 2 of error). With scale-free observations and actions, scaling is an exact "
              "symmetry of any policy wherever `u_max` and the noise do not set a scale (all tasks but "
              "Ring10Sat and SmallWorld20Noisy), negation one of any odd (e.g. linear) policy; a shift is "
              "not a symmetry of the plant (`-alpha_i x_i + sum_j beta_ij x_j` does not preserve consensus "
              "states), so it tests how well a policy compensates the plant.", ""]
    cases = [c for c in SYMMETRY_CASES if c != "nominal"]
    lines += ["| task | policy | " + " | ".join(f"dJ {c}" for c in cases) + " |",
              "|---|---|" + "---|" * len(cases)]
    for tid, t in tasks.items():
        for p in ("adaptive", "adaptive-tuned"):
            d = (t["baselines"].get(p) or {}).get("symmetry_dJ")
            if d:
                lines.append(f"| {tid} | {p} | " + " | ".join(f"{d[c]:+.2f}" for c in cases) + " |")
        for algo in algos:
            rs = [r for r in runs if r["task"] == tid and r["algo"] == algo and r["symmetry_dJ"]]
            if rs:
                vals = [np.mean([r["symmetry_dJ"][c] for r in rs]) for c in cases]
                row = " | ".join(f"{v:+.2f}" for v in vals)
                lines.append(f"| {tid} | {algo} (mean of {len(rs)}) | {row} |")
    partial = [r for r in runs if not r["full_budget"]]
    hours = comp["run_elapsed_s"] / 3600
    lines += ["", "### Reproducing", "", "```",
              "pip install -c constraints-cpu.txt -e \".[train,plot,benchmark]\"",
              "consensus-tune --task all --write        # the shipped tuned baselines (validation seeds)",
              "consensus-benchmark run --algos ppo --seeds 0-4 --tasks all --jobs 2",
              "consensus-benchmark run --algos recurrent-ppo sac --seeds 0-2 --tasks beyond-paper --jobs 2",
              "consensus-benchmark report", "```", "",
              f"Wall time of the `run` commands here: {hours:.1f} h ({comp['machine']}, shared with other "
              f"jobs, two runs at a time); training {comp['train_wall_s_total'] / 3600:.1f} h and evaluation "
              f"{comp['eval_wall_s_total'] / 3600:.2f} h of process time in all. "
              "`consensus-eval --task <id> --policy zero adaptive adaptive-tuned oracle "
              f"sb3:{results}/runs/<id>/ppo/seed0` scores one run again.", ""]
    if partial:
        lines += [f"{len(partial)} runs used another budget than their task's and are included above.", ""]
    if res["skipped"]:
        lines += ["Left out (task definition or seeds differ): " + "; ".join(res["skipped"]), ""]
    lines += ["### Adding results", "", "Write one `scores.json` per run under "
              f"`{results}/runs/<task>/<algo>/seed<k>/` in the format documented in "
              "`training/benchmark_report.py` (the mean `J` over the task's test seeds, from the task's "
              "env), then `consensus-benchmark report`.", ""]
    return "\n".join(lines)


def _losses(tasks: dict[str, Any], runs: list[dict[str, Any]], algos: list[str]) -> list[str]:
    """The comparison of every learner with the classical controllers, task by task."""
    if not algos:
        return ["(no learner runs yet)"]
    beat = [r for r in runs if r["S"] > 1.0]
    out = [f"{len(beat)} of {len(runs)} learned runs beat `adaptive-tuned` (S > 1). Per task, each learner's "
           "mean S over its seeds against the classical controllers (S of the untuned `fixed-gain`, the "
           "paper's `adaptive`, and `fixed-gain-tuned`):", "",
           "| task | " + " | ".join(algos) + " | fixed-gain | adaptive | fixed-gain-tuned |",
           "|---|" + "---|" * (len(algos) + 3)]
    below_untuned = []
    for tid, t in tasks.items():
        cells = []
        for algo in algos:
            s = [r["S"] for r in runs if r["task"] == tid and r["algo"] == algo]
            cells.append(f"{np.mean(s):.2f}" if s else "-")
            untuned = min(t["baselines"][p]["S"] for p in ("fixed-gain", "adaptive") if p in t["baselines"])
            if s and np.mean(s) < untuned:
                below_untuned.append(f"{algo} on {tid}")
        b = t["baselines"]
        cells += [f"{b[p]['S']:.2f}" if p in b else "-"
                  for p in ("fixed-gain", "adaptive", "fixed-gain-tuned")]
        out.append(f"| {tid} | " + " | ".join(cells) + " |")
    if below_untuned:
        out += ["", "Below both untuned classical controllers (mean S): " + ", ".join(below_untuned) + "."]
    return out


def report(args: Any) -> list[Path]:
    """Write the JSON, the figure and the markdown page; returns their paths."""
    res = build(args.results, args.reps)
    json_path = Path(args.json or Path(args.results) / "v1.json")
    write_json(json_path, res)
    written = [json_path]
    figure_rel = None
    if args.figure and any(k != "taus" for k in res["profile"]):
        fig = plot_profile(res, args.figure)
        written.append(fig)
        try:
            figure_rel = str(fig.resolve().relative_to(Path(args.docs).resolve().parent))
        except ValueError:
            figure_rel = str(fig)
    page = Path(args.docs)
    kept = ""
    if page.is_file():
        old = page.read_text(encoding="utf-8")
        if KEEP_MARKER in old:
            kept = old.split(KEEP_MARKER, 1)[1]
    write_text(page, markdown(res, figure_rel, args.results) + "\n" + KEEP_MARKER + kept)
    written.append(Path(args.docs))
    return written
