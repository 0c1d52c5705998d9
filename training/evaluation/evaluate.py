"""``consensus-eval``: every policy, classical or learned, through one evaluation path.

For each scenario and policy, all seeds run as one batch on the batched core
(:func:`consensus_env.simulate.simulate_batch`): seed ``s`` draws the instance (coefficients
and ``x0``) from ``np.random.default_rng(s)``, so every policy sees the same instances
(paired seeding). Printed: a table per (scenario, policy) with the mean and 95% t-interval over
seeds of each metric.

Output files (:mod:`training.files`: a file atomically, a pipe or a terminal written through; each
path checked before anything runs):

* ``--json PATH``: ``{"config": {...}, "results": [{"scenario", "policy", "seed", "metrics":
  {"final_error", "disagreement", "tracking_ise", "time_to_consensus", "control_effort",
  "diverged"}, "final_x": [...]}, ...], "summary": [...]}``. JSON has no infinity: a
  ``time_to_consensus`` of a run that never settles is ``null`` (any other non-finite metric
  would be ``null`` too; the core's divergence guard keeps them finite). ``summary`` has one entry per
  (scenario, policy): ``{"scenario", "policy", "n", "diverged", "not_settled", "metrics":
  {name: {"mean", "ci95": [low, high] | null, "n"}}}`` (``ci95`` is ``null`` for one value;
  ``time_to_consensus`` statistics are over the settled runs only, ``mean`` ``null`` if none).
* ``--csv PATH``: one row per run; a never-settled ``time_to_consensus`` is ``inf``.
* ``--plot DIR``: ``figure1_zero.png`` (the paper's Figure 1: zero input), ``figure2_adaptive.png``
  (Figure 2), ``figure2_estimates.png`` (the adaptive estimates), and ``trajectories_<policy>.png``
  for the other policies; first seed of each scenario.

Generalisation suite: ``--suite NAME`` (:mod:`consensus_env.suites`) evaluates a split's
train and test cases (``--side train|test|both``) instead of ``--scenario``, with the same paired
seeds for every case and policy; ``--set`` overrides apply on top of every case. With link
failures the table adds the per-episode fraction of time the graph was connected and the
time-averaged ``lambda_2`` (also in the JSON results as ``link_connected_fraction`` and
``link_mean_lambda2``).

Policies: ``zero``, ``fixed-gain``, ``consensus``, ``adaptive``, ``oracle`` (privileged), and
``PREFIX:ARG`` specs resolved by :data:`POLICY_LOADERS`: ``policy:PATH``, ``sb3:PATH``,
``benchmarl:PATH``, ``rllib:PATH`` load the safe saved policy (:mod:`consensus_env.policies`) in
``PATH`` or ``PATH/policy/`` (:func:`load_learned`; nothing is unpickled: a run holding only a
framework's checkpoints is refused, naming ``consensus-export``); :func:`register_policy_loader`
adds more.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from baselines import (
    PAPER_K,
    AdaptiveController,
    ConsensusProtocolController,
    ControlContext,
    FixedGainController,
    OracleController,
    Policy,
    ZeroController,
    make_context,
)
from consensus_env.conditions import LINK_STAT_KEYS
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.policies import PREFIXES, BoundPolicy, SavedPolicy, load_saved
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario
from consensus_env.simulate import METRIC_NAMES, BatchTrajectory, Trajectory, num_steps, simulate_batch
from consensus_env.suites import get_split
from training import cli
from training.args import DEFAULT_POLICIES, EvalArgs, check_seed, parse, parse_literal, parse_overrides
from training.evaluation.figures import write_figures
from training.evaluation.stats import summarize
from training.files import PROBE_BYTES, check_writable, write_text
from training.task_runs import eval_task_cli

PROG = "consensus-eval"


def parse_args(argv: Sequence[str] | None = None) -> EvalArgs:
    """:class:`~training.args.EvalArgs` from the command line."""
    return parse(EvalArgs, argv, PROG, (__doc__ or "").split("\n\n")[0].replace("``", ""))


# ---------------------------------------------------------------------------- policies
PolicyFactory = Callable[[ControlContext, EvalArgs], Policy]
PolicyLoader = Callable[..., Policy]


def _gains(ctx: ControlContext, args: EvalArgs) -> Any:
    if args.k is not None:
        return parse_literal("--k", args.k)
    sc = ctx.scenario
    return PAPER_K if sc.name.startswith("paper-") and sc.n_agents == len(PAPER_K) else 5.0


POLICIES: dict[str, PolicyFactory] = {
    "zero": lambda ctx, args: ZeroController(ctx),
    "fixed-gain": lambda ctx, args: FixedGainController(ctx, k=_gains(ctx, args)),
    "consensus": lambda ctx, args: ConsensusProtocolController(ctx),
    "adaptive": lambda ctx, args: AdaptiveController(ctx, k=_gains(ctx, args),
                                                     gamma=parse_literal("--gamma", args.gamma)),
    "oracle": lambda ctx, args: OracleController(ctx),
}
"""Named policies; each factory builds a fresh controller from an env-like context."""

def bind_for_simulation(saved: SavedPolicy, ctx: ControlContext) -> BoundPolicy:
    """``saved`` bound to a context of :func:`simulate_batch`: the context's builder takes the
    policy's ``prev_action`` / ``time_feature`` (the engine simulate_batch builds then computes them;
    everything else, scale-free observations and the neighbour slots included, is checked)."""
    o = saved.spec.observation
    builder = LocalObservation(ctx.scenario.graph, prev_action=o.prev_action, time_feature=o.time_feature,
                               dtype=np.float64)
    return saved.bind(dataclasses.replace(ctx, observation_builder=builder))


def load_learned(spec: str, ctx: ControlContext) -> Policy:
    """``PREFIX:PATH`` (:data:`consensus_env.policies.PREFIXES`): the saved policy in ``PATH`` or
    ``PATH/policy/``, bound for the simulation (:func:`bind_for_simulation`)."""
    return bind_for_simulation(load_saved(spec), ctx)


POLICY_LOADERS: dict[str, PolicyLoader | str] = {prefix: load_learned for prefix in PREFIXES}
"""``PREFIX:ARG`` policies: ``PREFIX -> loader(spec, env) -> Policy`` (or a lazy
``"module:function"`` string). The extension point for learned policies."""


def register_policy_loader(prefix: str, loader: PolicyLoader | str) -> None:
    """Make ``--policy PREFIX:ARG`` call ``loader("PREFIX:ARG", env)``."""
    POLICY_LOADERS[prefix] = loader


def _resolve_loader(prefix: str) -> PolicyLoader:
    loader = POLICY_LOADERS[prefix]
    if isinstance(loader, str):
        mod, _, fn = loader.partition(":")
        try:
            loader = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as exc:
            raise InvalidParameterError(f"policy: {prefix}: policies are not available ({exc})") from None
    if not callable(loader):
        raise InvalidParameterError(f"policy: {prefix}: the registered loader is not callable")
    return loader


def check_policy_spec(spec: str) -> None:
    """Raise :class:`InvalidParameterError` for an unknown policy name or prefix."""
    if spec in POLICIES:
        return
    prefix, sep, _ = spec.partition(":")
    if sep and prefix in POLICY_LOADERS:
        return
    raise InvalidParameterError(
        f"policy: unknown {spec!r}; known: {', '.join(POLICIES)}, or "
        f"{', '.join(p + ':ARG' for p in POLICY_LOADERS)}"
    )


def make_policy(spec: str, ctx: ControlContext, args: EvalArgs) -> Policy:
    """A fresh policy for ``spec`` built from ``ctx``."""
    check_policy_spec(spec)
    if spec in POLICIES:
        return POLICIES[spec](ctx, args)
    prefix = spec.partition(":")[0]
    policy: Policy = _resolve_loader(prefix)(spec, ctx)
    return policy


# ---------------------------------------------------------------------------- evaluation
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


def build_scenarios(args: EvalArgs) -> list[Scenario]:
    """Validate names and overrides; raises before anything runs."""
    if args.suite is not None:
        return get_split(args.suite).scenarios(args.side, parse_overrides(args.set))
    known = list_scenarios()
    for name in args.scenario:
        if name not in known:
            raise InvalidParameterError(f"scenario: unknown {name!r}; known: {', '.join(known)}")
    overrides = parse_overrides(args.set)
    return [make_scenario(name, **overrides) for name in args.scenario]


def memory_limit() -> int:
    """Bytes one evaluation batch may record: half the machine's physical memory (4 GiB where
    that is unknown)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")) // 2
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return 4 << 30


def check_memory(k_steps: int, seeds: int, n_agents: int) -> None:
    """Refuse a batch whose recorded trajectories (``x``, ``r``, ``u`` and the link statistics,
    float64, ``(steps + 1, seeds, n)``) cannot fit in :func:`memory_limit`.

    Raises:
        InvalidParameterError: naming the size and the limit.
    """
    need = 8 * (k_steps + 1) * seeds * (3 * n_agents + 2)
    limit = memory_limit()
    if need > limit:
        raise InvalidParameterError(
            f"--seeds / --horizon / --dt: a batch records {_count(k_steps + 1)} steps x {seeds} seeds x "
            f"{n_agents} agents, about {need / 2**30:.3g} GiB; at most {limit / 2**30:.3g} GiB (half this "
            f"machine's memory): use fewer seeds, a shorter --horizon or a larger --dt")


def _count(v: int) -> str:
    return f"{v:,}" if v < 10**12 else f"{float(v):.3g}"


def check_finite_metrics(m: dict[str, np.ndarray], scenario: str, policy: str, args: EvalArgs) -> None:
    """Raise when a metric other than ``time_to_consensus`` (infinite when a run never settles) is
    not finite: the numbers left float64's range (``--dt`` or ``--horizon`` far too large)."""
    for name in METRIC_NAMES:
        if name not in ("time_to_consensus", "diverged") and not np.isfinite(m[name]).all():
            raise InvalidParameterError(
                f"{scenario}, {policy}: {name} is not finite (dt={args.dt!r}, horizon={args.horizon!r}: the "
                f"values left float64's range); use a smaller --dt or --horizon")


def evaluate(args: EvalArgs, *, progress: Callable[[int], None] | None = None,
             record_estimates: bool = False,
             policies: dict[str, Callable[[ControlContext], Policy]] | None = None) -> EvalResult:
    """Run every (scenario, policy) over the paired seeds. ``policies`` adds in-memory policies
    (``spec -> factory(ctx)``; the trainer's current model) to the named ones. Raises
    ConsensusEnvError on bad input."""
    extra = policies or {}
    if isinstance(args.seeds, bool) or args.seeds < 1:
        raise InvalidParameterError(f"seeds: must be an int >= 1, got {args.seeds!r}")
    if args.seed < 0:
        raise InvalidParameterError(f"seed: must be >= 0, got {args.seed!r}")
    check_seed("seed", args.seed + args.seeds - 1)
    if not (math.isfinite(args.eps) and args.eps > 0):
        raise InvalidParameterError(f"eps: must be a finite number > 0, got {args.eps!r}")
    k_steps = num_steps(args.horizon, args.dt)
    for spec in args.policy:
        if spec not in extra:
            check_policy_spec(spec)
    scenarios = build_scenarios(args)
    for sc in scenarios:
        check_memory(k_steps, args.seeds, sc.n_agents)
    seeds = list(range(args.seed, args.seed + args.seeds))
    config = {**asdict(args), "seeds_list": seeds, "overrides": parse_overrides(args.set),
              "steps": k_steps, "eps_consensus": args.eps}
    results: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    trajectories: dict[tuple[str, str], Trajectory] = {}
    for sc in scenarios:
        for spec in args.policy:
            ctx = make_context(sc, dt=args.dt, max_cycles=k_steps)
            policy = extra[spec](ctx) if spec in extra else make_policy(spec, ctx, args)
            batch: BatchTrajectory = simulate_batch(
                sc, policy, horizon=args.horizon, dt=args.dt, seeds=seeds, method=args.method,
                estimate_rows=(0,) if record_estimates else None, progress=progress)
            m = batch.metrics(args.eps)
            check_finite_metrics(m, sc.name, spec, args)
            for b, seed in enumerate(seeds):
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


def run(args: EvalArgs, out: Any = None) -> EvalResult:
    """Evaluate, print the table (to ``out``, default stdout), write the requested files."""
    out = sys.stdout if out is None else out
    if args.task is not None:  # a benchmark task: training.task_runs
        policies = [] if args.policy == list(DEFAULT_POLICIES) else args.policy
        ev = eval_task_cli(args.task, policies or ["zero", "adaptive", "adaptive-tuned", "oracle"],
                           count=args.test_seeds or None, symmetry=args.symmetry, json_path=args.json,
                           out=out)
        return EvalResult(config=asdict(args), results=[], summary=ev.rows(), trajectories={})
    for flag, target in (("--json", args.json), ("--csv", args.csv)):  # before any work
        if target:
            check_writable(target, flag, probe_bytes=PROBE_BYTES)
    if args.plot:
        check_writable(args.plot, "--plot", directory=True, probe_bytes=PROBE_BYTES)
    k_steps = num_steps(args.horizon, args.dt)
    n_cases = len(build_scenarios(args)) if args.suite is not None else len(args.scenario)
    bar, advance = _progress_bar(k_steps * n_cases * len(args.policy), args.progress)
    try:
        result = evaluate(args, progress=advance, record_estimates=args.plot is not None)
    finally:
        if bar is not None:
            bar.stop()
    print(format_table(result.summary), file=out)
    if args.json:
        write_text(args.json, json.dumps(result.to_json(), indent=2, allow_nan=False, default=str),
                   what="--json")
    if args.csv:
        write_text(args.csv, to_csv(result.results), what="--csv")
    if args.plot:
        for path in write_figures(result.trajectories, args.plot):
            print(f"wrote {path}", file=out)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (2 on bad input, 130 on Ctrl-C, with a
    one-line message: :mod:`training.cli`)."""
    args = parse_args(argv)

    def body() -> None:
        run(args)

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
