"""Policies on a benchmark task (:mod:`consensus_env.benchmark`): ``consensus-eval --task``.

:func:`evaluate_task` runs every policy (a spec of :func:`training.policies.resolve`: the
classical names, the tuned baselines, saved policies ``policy:PATH``, ``sb3:PATH``, ...) on the
same seeds of a task, paired, recorded by the package's one episode loop and scored from the
recorded trajectory (:func:`consensus_env.benchmark.run_episodes`). It scores the task's own
scenario and, on the test split, every test case of a generalisation task (each on those of the
seeds within its first ``test_count`` test seeds). The references of the normalised score
``S = (J_zero - J) / (J_zero - J_adaptive-tuned)``, ``zero`` and ``adaptive-tuned``, run once per
scenario, whether asked for or not. ``symmetry=True`` also runs each policy on the
:data:`~consensus_env.benchmark.SYMMETRY_CASES` of the task's own scenario.

The result (:class:`TaskEvaluation`) holds one entry per (case, policy, seed)
(:meth:`~TaskEvaluation.results`: ``J``, ``final_error`` over ``s0``, ``ise``, ``effort``,
``peak_input``, ``diverged``, ``episode_return``) and one summary row per (case, policy)
(:meth:`~TaskEvaluation.rows`: the mean and 95% t half-width of ``J``, ``S``, the secondary
metrics' means).
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from consensus_env.benchmark import SYMMETRY_CASES, EpisodeScores, Task, normalised_score, run_episodes
from consensus_env.errors import InvalidParameterError
from training.evaluation.stats import t_interval
from training.policies import PolicyEntry, resolve

#: The references of ``S``: zero input (0) and the tuned paper controller (1).
FLOOR, REFERENCE = "zero", "adaptive-tuned"
#: The per-run metrics, :class:`~consensus_env.benchmark.EpisodeScores` field -> result key.
RUN_METRICS: dict[str, str] = {"primary": "J", "final_error": "final_error", "ise": "ise", "effort": "effort",
                               "peak_input": "peak_input", "diverged": "diverged",
                               "episode_return": "episode_return"}


@dataclass
class CaseScores:
    """The scores of every policy on one scenario of a task: the task's own (``case`` ``None``) or
    a test case; ``j_zero`` and ``j_tuned`` the references of ``S`` on its seeds."""

    case: str | None
    scenario: str
    seeds: list[int]
    scores: dict[str, EpisodeScores]
    j_zero: float
    j_tuned: float

    def s(self, policy: str) -> float:
        """``S`` of ``policy`` (from its mean ``J``)."""
        return float(normalised_score(np.mean(self.scores[policy].primary), self.j_zero, self.j_tuned))


@dataclass
class TaskEvaluation:
    """Every requested policy on a task's seeds (module docstring). ``symmetry[policy][case]``:
    the symmetry split of the task's own scenario."""

    task: Task
    split: str
    policies: list[str]
    cases: list[CaseScores]
    symmetry: dict[str, dict[str, EpisodeScores]] = field(default_factory=dict)

    def results(self) -> list[dict[str, Any]]:
        """One entry per (case, policy, seed): ``{"task", "case", "scenario", "policy", "seed",
        "metrics": {J, final_error, ise, effort, peak_input, diverged, episode_return}}``."""
        out = []
        for c in self.cases:
            for policy in self.policies:
                s = c.scores[policy]
                for b, seed in enumerate(s.seeds):
                    metrics = {key: _value(getattr(s, name)[b]) for name, key in RUN_METRICS.items()}
                    out.append({"task": self.task.id, "case": c.case, "scenario": c.scenario,
                                "policy": policy, "seed": int(seed), "metrics": metrics})
        return out

    def rows(self) -> list[dict[str, Any]]:
        """One summary row per (case, policy): mean and 95% t half-width of ``J``, ``S``, the
        median final error, the means of the other metrics, the diverged count."""
        out = []
        for c in self.cases:
            for policy in self.policies:
                s = c.scores[policy]
                j, half = t_interval(s.primary.tolist())
                row: dict[str, Any] = {
                    "case": c.case, "scenario": c.scenario, "policy": policy, "J": j, "J_ci95": half,
                    "S": c.s(policy), "final_error": float(np.median(s.final_error)),
                    "ise": float(np.mean(s.ise)), "effort": float(np.mean(s.effort)),
                    "peak_input": float(np.mean(s.peak_input)),
                    "episode_return": float(np.mean(s.episode_return)), "diverged": int(s.diverged.sum()),
                    "n": len(s.seeds)}
                if c.case is None and policy in self.symmetry:
                    base = float(np.mean(self.symmetry[policy]["nominal"].primary))
                    row["symmetry_dJ"] = {k: float(np.mean(v.primary)) - base
                                          for k, v in self.symmetry[policy].items() if k != "nominal"}
                out.append(row)
        return out

    def scored(self) -> str:
        """What was scored, in one line per scenario: its seeds and the references' ``J``."""
        lines = []
        for c in self.cases:
            what = "the task's own scenario" if c.case is None else f"test case {c.case}"
            seeds = f"{len(c.seeds)} {self.split} seed{'s' if len(c.seeds) > 1 else ''}"
            lines.append(f"{c.scenario}: {what}, {seeds} {c.seeds[0]}..{c.seeds[-1]}; J_zero {c.j_zero:.3f}, "
                         f"J_{REFERENCE} {c.j_tuned:.3f}")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        return {"task": self.task.id, "definition_hash": self.task.definition_hash(), "split": self.split,
                "policies": self.policies,
                "cases": [{"case": c.case, "scenario": c.scenario, "seeds": c.seeds, "J_zero": c.j_zero,
                           "J_tuned": c.j_tuned} for c in self.cases],
                "results": self.results(), "summary": self.rows(),
                "symmetry_J": {p: {k: float(np.mean(v.primary)) for k, v in cases.items()}
                               for p, cases in self.symmetry.items()}}


def _value(v: Any) -> Any:
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    f = float(v)
    return f if np.isfinite(f) else None


def task_seeds(task: Task, split: str = "test", count: int | None = None,
               first: int | None = None) -> list[int]:
    """``count`` consecutive seeds of ``split`` from ``first`` (default: the split's first seed; all
    of the split's seeds from there when ``count`` is ``None``).

    Raises:
        InvalidParameterError: ``first`` outside the split's range, or too many seeds from it.
    """
    start, stop = getattr(task, f"{split}_seeds") if split in ("train", "validation", "test") else (0, 0)
    task.seeds(split, 1)  # (an unknown split is refused here)
    lo = start if first is None else first
    if isinstance(lo, bool) or not isinstance(lo, int) or not start <= lo < stop:
        raise InvalidParameterError(f"seed: {task.id}'s {split} seeds are {start}..{stop - 1}; the first "
                                    f"seed must be among them, got {lo!r}")
    n = stop - lo if count is None else count
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= stop - lo:
        raise InvalidParameterError(f"seeds: at most {stop - lo} {split} seeds of {task.id} from seed {lo} "
                                    f"(its range {start}..{stop - 1}); got {count!r}")
    return list(range(lo, lo + n))


def case_seeds(task: Task, label: str, seeds: Sequence[int]) -> list[int]:
    """Those of ``seeds`` a test case is scored on: within its first ``test_count`` test seeds."""
    count = task.test_case(label).test_count
    if count is None:
        return list(seeds)
    last = task.test_seeds[0] + count
    return [s for s in seeds if s < last]


def evaluate_task(task: Task, specs: Sequence[str], *, split: str = "test",
                  seeds: Sequence[int] | None = None,
                  symmetry: bool = False, cases: bool = True, k: Any = None, gamma: float | None = None,
                  policies: Mapping[str, PolicyEntry] | None = None,
                  progress: Callable[[str], None] | None = None) -> TaskEvaluation:
    """Every policy of ``specs`` on the same ``seeds`` of ``split`` (default: all of them) of
    ``task`` (module docstring). ``cases``: on the test split, the test cases too. ``k``,
    ``gamma``: the gains of ``fixed-gain`` and ``adaptive``. ``policies``: policies resolved
    already (``spec -> PolicyEntry``, e.g. an in-memory model), used instead of resolving their
    specs. ``progress(label)`` is called before each scenario."""
    given = dict(policies or {})
    resolved = {spec: given[spec] if spec in given else resolve(spec, task=task, k=k, gamma=gamma)
                for spec in dict.fromkeys([FLOOR, REFERENCE, *specs])}  # unknown names fail before any run
    seed_list = task.seeds(split) if seeds is None else [int(s) for s in seeds]
    labels: list[str | None] = [None]
    if cases and split == "test":
        labels += [c.label for c in task.test_cases]
    out: list[CaseScores] = []
    for label in labels:
        cs = seed_list if label is None else case_seeds(task, label, seed_list)
        if not cs:
            continue
        name = task.id if label is None else f"{task.id}/{label}"
        if progress is not None:
            progress(name)
        scores = {spec: run_episodes(task.make_env_kwargs(e.interface, case=label), e.factory, cs)
                  for spec, e in resolved.items()}
        out.append(CaseScores(label, name, cs, scores, float(np.mean(scores[FLOOR].primary)),
                              float(np.mean(scores[REFERENCE].primary))))
    sym: dict[str, dict[str, EpisodeScores]] = {}
    if symmetry:
        for spec in specs:
            e = resolved[spec]
            sym[spec] = {c: run_episodes(task.make_env_kwargs(e.interface, symmetry=c), e.factory, seed_list)
                         for c in SYMMETRY_CASES}
    requested = list(dict.fromkeys(specs)) or list(resolved)
    return TaskEvaluation(task=task, split=split, policies=requested, cases=out, symmetry=sym)


def format_evaluation(ev: TaskEvaluation) -> str:
    """The table ``consensus-eval --task`` prints: what was scored, one row per (case, policy)."""
    head = ["scenario", "policy", "J (primary)", "S", "final_error/s0 (median)", "ISE/s0^2", "effort/s0^2",
            "diverged"]
    rows = []
    summary = ev.rows()
    sym_cases = [c for c in SYMMETRY_CASES if c != "nominal"]
    with_sym = any("symmetry_dJ" in r for r in summary)
    if with_sym:
        head += [f"dJ {c}" for c in sym_cases]
    for r in summary:
        j = f"{r['J']:.3f}" + ("" if r["J_ci95"] is None else f" ± {r['J_ci95']:.3f}")
        cells = [r["scenario"], r["policy"], j, f"{r['S']:.3f}", f"{r['final_error']:.3g}", f"{r['ise']:.3g}",
                 f"{r['effort']:.3g}", f"{r['diverged']}/{r['n']}"]
        if with_sym:
            cells += [f"{r['symmetry_dJ'][c]:+.3f}" if "symmetry_dJ" in r else "-" for c in sym_cases]
        rows.append(cells)
    widths = [max(len(x[i]) for x in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(x, widths, strict=True)).rstrip() for x in [head, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join([
        f"{ev.task.id} ({ev.task.summary})", ev.scored(), *lines,
        f"J: mean over the K={ev.task.max_cycles} steps of log10(1e-4 + min(RMS_i|x_i - mean(x0)|/s0, 1e3)), "
        "mean ± 95% t half-width over seeds (lower is better)",
        f"S = (J_zero - J) / (J_zero - J_{REFERENCE}) on each scenario's seeds: 0 = zero input, "
        f"1 = {REFERENCE}; the oracle is privileged (a reference)"])


def to_csv(ev: TaskEvaluation) -> str:
    """One row per (case, policy, seed)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    keys = list(RUN_METRICS.values())
    w.writerow(["task", "case", "scenario", "policy", "seed", *keys])
    for r in ev.results():
        m = r["metrics"]
        w.writerow([r["task"], r["case"] or "", r["scenario"], r["policy"], r["seed"],
                    *(int(m[k]) if k == "diverged" else "nan" if m[k] is None else repr(m[k])
                      for k in keys)])
    return buf.getvalue()
