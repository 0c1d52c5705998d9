"""``consensus-eval``: every policy, classical or learned, through one evaluation path.

Policies are specs of the one registry, :func:`training.policies.resolve`: ``zero``,
``fixed-gain``, ``consensus``, ``adaptive``, ``oracle`` (privileged), ``fixed-gain-tuned`` and
``adaptive-tuned`` (with ``--task``), and saved policies ``policy:PATH``, ``sb3:PATH``,
``benchmarl:PATH``, ``rllib:PATH`` (the safe format, :mod:`consensus_env.policies`: nothing is
unpickled; a run holding only a framework's checkpoints is refused, naming ``consensus-export``).

Two modes:

* ``--scenario NAME ... [--set KEY=VALUE]`` (:func:`evaluate`): for each scenario and policy, all
  seeds run as one batch (:func:`consensus_env.simulate.simulate_batch`): seed ``s`` draws the
  instance (coefficients and ``x0``) from ``np.random.default_rng(s)``, so every policy sees the
  same instances (paired seeding). Printed: a table per (scenario, policy) with the mean and 95%
  t-interval over seeds of each metric; with link failures also the per-episode fraction of time
  the graph was connected and the time-averaged ``lambda_2`` (in the JSON results as
  ``link_connected_fraction`` and ``link_mean_lambda2``). A learned policy acts on plain
  observations with ``u = u_max a``: one trained on a benchmark task (its observations, actions
  and definition hash) is refused here in one line, naming ``--task``.
* ``--task ID`` (:func:`training.evaluation.tasks.evaluate_task`): a benchmark task's test seeds
  (``--seeds N`` of them from ``--seed S``, which must be a test seed; default all), its own
  scenario and, for a generalisation task, every test case; the primary metric ``J``, the
  normalised score ``S`` and the secondary metrics, per run and per (case, policy).

Output files (:mod:`training.files`: a file atomically, a pipe or a terminal written through; each
path checked before anything runs):

* ``--json PATH``, scenario mode: ``{"config": {...}, "args": {...}, "results": [{"scenario",
  "policy", "seed", "metrics": {"final_error", "disagreement", "tracking_ise",
  "time_to_consensus", "control_effort", "diverged"}, "final_x": [...]}, ...], "summary": [...]}``.
  JSON has no infinity: a ``time_to_consensus`` of a run that never settles is ``null`` (any
  other non-finite metric would be ``null`` too; the core's divergence guard keeps them finite).
  ``summary`` has one entry per (scenario, policy): ``{"scenario", "policy", "n", "diverged",
  "not_settled", "metrics": {name: {"mean", "ci95": [low, high] | null, "n"}}}`` (``ci95`` is
  ``null`` for one value; ``time_to_consensus`` statistics are over the settled runs only,
  ``mean`` ``null`` if none). Task mode: :meth:`~training.evaluation.tasks.TaskEvaluation.to_json`
  (``results``: one entry per (case, policy, seed); ``summary``: one per (case, policy)).
* ``--csv PATH``: one row per run; a never-settled ``time_to_consensus`` is ``inf``.
* ``--plot DIR`` (scenario mode): ``figure1_zero.png`` (the paper's Figure 1: zero input),
  ``figure2_adaptive.png`` (Figure 2), ``figure2_estimates.png`` (the adaptive estimates), and
  ``trajectories_<policy>.png`` for the other policies; first seed of each scenario.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from baselines import ControlContext, make_context
from consensus_env import limits
from consensus_env.benchmark import get_task
from consensus_env.conditions import LINK_STAT_KEYS
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario
from consensus_env.simulate import METRIC_NAMES, BatchTrajectory, Trajectory, num_steps, simulate_batch
from training import cli
from training.args import check_seed, option, parse, parse_literal, parse_overrides
from training.evaluation import tasks
from training.evaluation.figures import write_figures
from training.evaluation.stats import summarize
from training.files import PROBE_BYTES, check_writable, write_text
from training.policies import PolicyEntry, known, resolve

PROG = "consensus-eval"
PAPER_SCENARIOS: tuple[str, ...] = ("paper-a", "paper-b", "paper-c", "paper-d")
#: The policies of a run without ``--policy``.
DEFAULT_POLICIES: tuple[str, ...] = ("zero", "adaptive", "oracle")
#: The policies of ``--task`` without ``--policy``.
DEFAULT_TASK_POLICIES: tuple[str, ...] = ("zero", "adaptive", "adaptive-tuned", "oracle")
#: The fields that only the scenario mode reads (``--task`` fixes them).
SCENARIO_FIELDS: tuple[str, ...] = ("scenario", "set", "horizon", "dt", "eps", "method", "plot")


@dataclass
class EvalArgs:
    """``consensus-eval``: every policy, classical or learned, through one evaluation path."""

    scenario: list[str] = option(
        lambda: f"scenarios (default: the four paper cases); known: {', '.join(list_scenarios())}",
        factory=lambda: list(PAPER_SCENARIOS), nargs="+", metavar="NAME", show_default=False)
    policy: list[str] | None = option(
        lambda: f"policies (default: {' '.join(DEFAULT_POLICIES)}; with --task "
                f"{' '.join(DEFAULT_TASK_POLICIES)}); known: {known()}. Saved policies load as JSON and "
                ".npz arrays only, never unpickled",
        None, nargs="+", metavar="NAME")
    seeds: int | None = option("paired seeds per (scenario, policy) (default 1; with --task all of the "
                               "task's test seeds from --seed)", None, metavar="N")
    seed: int | None = option("first seed; the seeds are seed .. seed + seeds - 1 (default 0; with --task "
                              "the task's first test seed, and a given one must be a test seed)", None,
                              metavar="S")
    horizon: float = option("episode length in seconds", 20.0, metavar="T")
    dt: float = option("control step in seconds", 0.01)
    set: list[str] = option("scenario override KEY=VALUE; VALUE is a Python literal (a bare word is a "
                            "string)", factory=list, metavar="KEY=VALUE")
    k: str | None = option("gains of adaptive / fixed-gain: a number or a tuple like 5,5,0 (default: "
                           "Remark 5 on the paper's 3-agent line, else 5)", None)
    gamma: str = option("adaptive learning rate(s): a number or a tuple", "5.0")
    eps: float = option("time-to-consensus band: max_i |x_i - mean(x0)| <= eps", 0.01)
    method: str = option("core integration method: auto, exact, rk4", "auto")
    json: str | None = option("write the results as JSON to this path", None, metavar="PATH")
    csv: str | None = option("write the per-run results as CSV to this path", None, metavar="PATH")
    plot: str | None = option("write paper-style PNG figures into this folder", None, metavar="DIR")
    progress: bool = option("show a progress bar on a terminal", True)
    task: str | None = option("a benchmark task (consensus-benchmark list) instead of --scenario: its test "
                              "seeds and test cases, primary metric J, normalised score S and secondary "
                              "metrics", None, metavar="ID")
    symmetry: bool = option("with --task: also the symmetry split (x0 negated, shifted, scaled 10x)", False)

    def policies(self) -> list[str]:
        """``--policy``, or the mode's default."""
        if self.policy:
            return list(self.policy)
        return list(DEFAULT_TASK_POLICIES if self.task is not None else DEFAULT_POLICIES)

    def gains(self) -> tuple[Any, Any]:
        """``(k, gamma)`` of ``--k`` and ``--gamma`` (``k`` ``None``: the default gains)."""
        k = None if self.k is None else parse_literal("--k", self.k)
        return k, parse_literal("--gamma", self.gamma)


def parse_args(argv: Sequence[str] | None = None) -> EvalArgs:
    """:class:`EvalArgs` from the command line."""
    return parse(EvalArgs, argv, PROG, (__doc__ or "").split("\n\n")[0].replace("``", ""))


# ---------------------------------------------------------------------------- the scenario mode
@dataclass
class EvalResult:
    """Everything one evaluation produced. ``trajectories[(scenario, policy)]`` is the first
    seed's run (with estimates when plotting was asked for)."""

    config: dict[str, Any]
    results: list[dict[str, Any]]
    summary: list[dict[str, Any]]
    trajectories: dict[tuple[str, str], Trajectory]

    def to_json(self) -> dict[str, Any]:
        return {"config": self.config, "results": self.results, "summary": self.summary}


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def simulation_context(scenario: Scenario, dt: float, steps: int, saved: Any = None) -> ControlContext:
    """The env-like context a policy of :func:`simulate_batch` is built from: float64 plain
    observations, with a saved policy's ``prev_action`` / ``time_feature`` (the engine computes
    them then; everything else the policy reads, scale-free observations and the neighbour slots
    included, is checked when it is bound)."""
    if saved is None:
        return make_context(scenario, dt=dt, max_cycles=steps)
    o = saved.spec.observation
    builder = LocalObservation(scenario.graph, prev_action=o.prev_action, time_feature=o.time_feature,
                               dtype=np.float64)
    return make_context(scenario, dt=dt, max_cycles=steps, observation_builder=builder)


def check_finite_metrics(m: dict[str, np.ndarray], scenario: str, policy: str, dt: float,
                         horizon: float) -> None:
    """Raise when a metric other than ``time_to_consensus`` (infinite when a run never settles) is
    not finite: the numbers left float64's range (``dt`` or ``horizon`` far too large)."""
    for name in METRIC_NAMES:
        if name not in ("time_to_consensus", "diverged") and not np.isfinite(m[name]).all():
            raise InvalidParameterError(
                f"{scenario}, {policy}: {name} is not finite (dt={dt!r}, horizon={horizon!r}: the values "
                "left float64's range); use a smaller dt or horizon")


def evaluate(scenarios: Sequence[Scenario], specs: Sequence[str], *, seeds: Sequence[int], horizon: float,
             dt: float, method: str = "auto", eps: float = 0.01, k: Any = None, gamma: float | None = None,
             policies: Mapping[str, PolicyEntry] | None = None,
             progress: Callable[[int], None] | None = None, record_estimates: bool = False) -> EvalResult:
    """Every (scenario, policy) of ``scenarios`` x ``specs`` over the same ``seeds`` (paired), for
    ``horizon`` seconds in steps of ``dt``. Specs resolve through :func:`training.policies.resolve`
    (``k``, ``gamma``: the gains of ``fixed-gain`` and ``adaptive``); ``policies`` holds entries
    resolved already (an in-memory model: :func:`training.policies.saved_entry`), used for their
    specs. Everything is checked before
    anything runs: the specs, the seeds, ``eps`` and the memory the recorded runs need
    (:func:`consensus_env.limits.check_trajectory`).

    Raises:
        ConsensusEnvError: bad input (one line naming it).
    """
    extra = dict(policies or {})
    if len(seeds) < 1:
        raise InvalidParameterError("seeds: need at least one seed")
    k_steps = num_steps(horizon, dt)
    for sc in scenarios:  # (before the seeds are listed: a range of 10^11 seeds is refused here)
        limits.check_trajectory(k_steps, len(seeds), sc.n_agents, param="seeds, horizon, dt")
    seed_list = [int(s) for s in seeds]
    for s in (seed_list[0], seed_list[-1]):
        check_seed("seed", s)
    if not (math.isfinite(eps) and eps > 0):
        raise InvalidParameterError(f"eps: must be a finite number > 0, got {eps!r}")
    entries = {spec: extra[spec] if spec in extra else resolve(spec, k=k, gamma=gamma)
               for spec in dict.fromkeys(specs)}
    config = {"scenarios": [sc.name for sc in scenarios], "policies": list(specs), "seeds": seed_list,
              "horizon": horizon, "dt": dt, "steps": k_steps, "method": method, "eps": eps, "k": k,
              "gamma": gamma}
    results: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    trajectories: dict[tuple[str, str], Trajectory] = {}
    for sc in scenarios:
        for spec in specs:
            entry = entries[spec]
            ctx = simulation_context(sc, dt, k_steps, entry.saved)
            policy = entry.factory(ctx) if entry.factory is not None else None
            batch: BatchTrajectory = simulate_batch(
                sc, policy, horizon=horizon, dt=dt, seeds=seed_list, method=method,
                estimate_rows=(0,) if record_estimates else None, progress=progress)
            m = batch.metrics(eps)
            check_finite_metrics(m, sc.name, spec, dt, horizon)
            for b, seed in enumerate(seed_list):
                results.append({
                    "scenario": sc.name, "policy": spec, "seed": seed,
                    "metrics": {
                        **{name: _finite_or_none(float(m[name][b])) for name in METRIC_NAMES[:-1]},
                        "diverged": bool(m["diverged"][b]),
                        **{name: float(m[name][b]) for name in LINK_STAT_KEYS if name in m},
                    },
                    "final_x": batch.x[int(batch.steps[b]), b].tolist(),
                })
            summary.append(summarize(sc.name, spec, m))
            if LINK_STAT_KEYS[0] in m:
                summary[-1]["links"] = {name: float(np.mean(m[name])) for name in LINK_STAT_KEYS}
            trajectories[(sc.name, spec)] = batch.row(0)
    return EvalResult(config=config, results=results, summary=summary, trajectories=trajectories)


def build_scenarios(args: EvalArgs) -> list[Scenario]:
    """``--scenario`` with ``--set``, validated (raises before anything runs)."""
    known_names = list_scenarios()
    for name in args.scenario:
        if name not in known_names:
            raise InvalidParameterError(f"scenario: unknown {name!r}; known: {', '.join(known_names)}")
    overrides = parse_overrides(args.set)
    return [make_scenario(name, **overrides) for name in args.scenario]


def scenario_inputs(args: EvalArgs) -> tuple[list[Scenario], dict[str, Any]]:
    """What the command line asks of :func:`evaluate`: the scenarios and its other arguments."""
    seeds, first = 1 if args.seeds is None else args.seeds, 0 if args.seed is None else args.seed
    if isinstance(seeds, bool) or seeds < 1:
        raise InvalidParameterError(f"seeds: must be an int >= 1, got {seeds!r}")
    check_seed("seed", first)
    check_seed("seed", first + seeds - 1)
    k, gamma = args.gains()
    return build_scenarios(args), {"specs": args.policies(), "seeds": range(first, first + seeds),
                                   "horizon": args.horizon, "dt": args.dt, "method": args.method,
                                   "eps": args.eps, "k": k, "gamma": gamma}


# ---------------------------------------------------------------------------- output
def _fmt(v: float) -> str:
    return f"{v:.3g}"


def _cell(entry: dict[str, Any], name: str) -> str:
    s = entry["metrics"][name]
    if s["mean"] is None:
        return "never"
    text = _fmt(s["mean"]) if s["ci95"] is None else f"{_fmt(s['mean'])} ± {_fmt(s['ci95'][1] - s['mean'])}"
    if name == "time_to_consensus" and entry["not_settled"]:
        text += f" ({entry['not_settled']} never)"
    return text


def format_table(summary: Sequence[dict[str, Any]]) -> str:
    """The printed table: mean ± 95% t half-width over seeds (one value when n=1)."""
    head = ["scenario", "policy", "n", "final_error", "disagreement", "tracking_ise", "t_consensus",
            "control_effort", "diverged"]
    rows = [[e["scenario"], e["policy"], str(e["n"]), *(_cell(e, m) for m in METRIC_NAMES[:-1]),
             str(e["diverged"])] for e in summary]
    if any("links" in e for e in summary):  # link failures: connectivity of the switching graph
        head += ["connected", "mean_lambda2"]
        for row, e in zip(rows, summary, strict=True):
            lk = e.get("links")
            row += ["-", "-"] if lk is None else [_fmt(lk[k]) for k in LINK_STAT_KEYS]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [head, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    ns = sorted({e["n"] for e in summary})
    note = ("values: mean ± 95% t-interval half-width over seeds" if ns != [1]
            else "n=1: single values (one seed per scenario)")
    return "\n".join([*lines, note, "t_consensus: first time after which max_i |x_i - mean(x0)| <= eps "
                      "to the end ('never': not within the horizon)"])


def to_csv(results: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["scenario", "policy", "seed", *METRIC_NAMES, "final_x"])
    for r in results:
        m = r["metrics"]
        ttc = m["time_to_consensus"]
        w.writerow([r["scenario"], r["policy"], r["seed"], repr(m["final_error"]), repr(m["disagreement"]),
                    repr(m["tracking_ise"]), "inf" if ttc is None else repr(ttc), repr(m["control_effort"]),
                    int(m["diverged"]), " ".join(repr(v) for v in r["final_x"])])
    return buf.getvalue()


def _progress_bar(total: int, enabled: bool) -> tuple[Any, Callable[[int], None] | None]:
    """A rich progress bar on stderr and its advance callback; ``(None, None)`` if disabled, not
    a terminal, or rich is missing."""
    if not enabled:
        return None, None
    try:
        from rich.console import Console
        from rich.progress import Progress
    except ImportError:  # pragma: no cover - rich is optional
        return None, None
    console = Console(stderr=True)
    if not console.is_terminal:
        return None, None
    bar = Progress(console=console, transient=True)
    task = bar.add_task("consensus-eval", total=total)
    bar.start()
    return bar, lambda k: bar.advance(task, k)


# ---------------------------------------------------------------------------- the command
def run_task(args: EvalArgs, out: Any = None) -> tasks.TaskEvaluation:
    """``consensus-eval --task ID``: the table of :func:`training.evaluation.tasks.evaluate_task`,
    the requested files."""
    out = sys.stdout if out is None else out
    defaults = EvalArgs()
    given = [f"--{name}" for name in SCENARIO_FIELDS if getattr(args, name) != getattr(defaults, name)]
    if given:
        raise InvalidParameterError(f"task: --task {args.task} fixes the scenario, dt, horizon and "
                                    f"integrator; {', '.join(given)} apply to --scenario only")
    task = get_task(str(args.task))
    seeds = tasks.task_seeds(task, "test", args.seeds, args.seed)
    k, gamma = args.gains()
    ev = tasks.evaluate_task(task, args.policies(), seeds=seeds, symmetry=args.symmetry, k=k, gamma=gamma)
    print(tasks.format_evaluation(ev), file=out)
    if args.json:
        write_text(args.json, json.dumps({"args": asdict(args), **ev.to_json()}, indent=2, allow_nan=False,
                                         default=str), what="--json")
    if args.csv:
        write_text(args.csv, tasks.to_csv(ev), what="--csv")
    return ev


def run(args: EvalArgs, out: Any = None) -> EvalResult | tasks.TaskEvaluation:
    """Evaluate, print the table (to ``out``, default stdout), write the requested files."""
    out = sys.stdout if out is None else out
    for flag, target in (("--json", args.json), ("--csv", args.csv)):  # before any work
        if target:
            check_writable(target, flag, probe_bytes=PROBE_BYTES)
    if args.task is not None:
        return run_task(args, out)
    if args.plot:
        check_writable(args.plot, "--plot", directory=True, probe_bytes=PROBE_BYTES)
    scenarios, kw = scenario_inputs(args)
    bar, advance = _progress_bar(num_steps(args.horizon, args.dt) * len(scenarios) * len(kw["specs"]),
                                 args.progress)
    try:
        result = evaluate(scenarios, progress=advance, record_estimates=args.plot is not None, **kw)
    finally:
        if bar is not None:
            bar.stop()
    print(format_table(result.summary), file=out)
    if args.json:
        doc = {"config": result.config, "args": asdict(args), "results": result.results,
               "summary": result.summary}
        write_text(args.json, json.dumps(doc, indent=2, allow_nan=False, default=str), what="--json")
    if args.csv:
        write_text(args.csv, to_csv(result.results), what="--csv")
    if args.plot:
        for path in write_figures(result.trajectories, args.plot):
            print(f"wrote {path}", file=out)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (2 on bad input, 130 on Ctrl-C, with a
    one-line message: :mod:`training.cli`)."""
    return cli.main(PROG, EvalArgs, lambda args: (run(args), None)[1], argv,
                    description=(__doc__ or "").split("\n\n")[0].replace("``", ""))


__all__ = ["EvalArgs", "EvalResult", "evaluate", "main", "parse_args", "run", "simulation_context"]

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
