"""``consensus-eval``: every policy, classical or learned, through one evaluation path.

For each scenario and policy, all seeds run as one batch on the batched core
(:func:`consensus_env.simulate.simulate_batch`): seed ``s`` draws the instance (coefficients
and ``x0``) from ``np.random.default_rng(s)``, so every policy sees the same instances
(paired seeding). Printed: a table per (scenario, policy) with the mean and 95% t-interval over
seeds of each metric.

Output files (written atomically: a temporary file in the same folder, then ``os.replace``):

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
``PREFIX:ARG`` specs resolved by :data:`POLICY_LOADERS` (``sb3:PATH`` loads a trained model
through ``training.sb3_policy.load_sb3_policy``); :func:`register_policy_loader` adds more.
"""

from __future__ import annotations

import argparse
import ast
import csv
import importlib
import io
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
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
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario
from consensus_env.simulate import METRIC_NAMES, BatchTrajectory, Trajectory, num_steps, simulate_batch

PAPER_SCENARIOS: tuple[str, ...] = ("paper-a", "paper-b", "paper-c", "paper-d")
DEFAULT_POLICIES: tuple[str, ...] = ("zero", "adaptive", "oracle")


# ---------------------------------------------------------------------------- arguments
@dataclass
class EvalArgs:
    """All arguments of ``consensus-eval`` (one field per flag)."""

    scenario: list[str] = field(default_factory=lambda: list(PAPER_SCENARIOS))
    """scenario names (``consensus_env.list_scenarios()``)"""
    policy: list[str] = field(default_factory=lambda: list(DEFAULT_POLICIES))
    """policies: zero, fixed-gain, consensus, adaptive, oracle, or PREFIX:ARG (sb3:PATH)"""
    seeds: int = 1
    """number of paired seeds per (scenario, policy)"""
    seed: int = 0
    """first seed; the seeds are seed .. seed + seeds - 1"""
    horizon: float = 20.0
    """episode length in seconds"""
    dt: float = 0.01
    """control step in seconds"""
    set: list[str] = field(default_factory=list)
    """scenario overrides KEY=VALUE (VALUE a Python literal; a bare word is a string)"""
    k: str | None = None
    """feedback gains of adaptive / fixed-gain: a number or a tuple; default (5, 5, 0) on the paper
    scenarios (Remark 5), else 5"""
    gamma: str = "5.0"
    """learning rate(s) of the adaptive controller: a number or a tuple"""
    eps: float = 0.01
    """band of time_to_consensus: max_i |x_i - mean(x0)| <= eps"""
    method: str = "auto"
    """integration method of the core: auto, exact, rk4"""
    json: str | None = None
    """write the results as JSON to this path"""
    csv: str | None = None
    """write the per-run results as CSV to this path"""
    plot: str | None = None
    """write paper-style figures (PNG) into this folder"""
    progress: bool = True
    """show a progress bar on a terminal"""
    suite: str | None = None
    """a generalisation split (consensus_env.suites) to evaluate instead of --scenario"""
    side: str = "both"
    """which side of the split: train, test or both"""


def build_parser() -> argparse.ArgumentParser:
    d = EvalArgs()
    p = argparse.ArgumentParser(
        prog="consensus-eval",
        description="Evaluate consensus controllers and learned policies on consensus_env scenarios.",
    )
    p.add_argument("--scenario", nargs="+", default=d.scenario, metavar="NAME",
                   help=f"scenarios (default: the four paper cases); known: {', '.join(list_scenarios())}")
    p.add_argument("--policy", nargs="+", default=d.policy, metavar="NAME",
                   help="zero, fixed-gain, consensus, adaptive, oracle, sb3:PATH "
                        "(default: zero adaptive oracle)")
    p.add_argument("--seeds", type=int, default=d.seeds, metavar="N", help="paired seeds (default 1)")
    p.add_argument("--seed", type=int, default=d.seed, metavar="S", help="first seed (default 0)")
    p.add_argument("--horizon", type=float, default=d.horizon, metavar="T", help="seconds (default 20)")
    p.add_argument("--dt", type=float, default=d.dt, help="control step in seconds (default 0.01)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="scenario override, repeatable; VALUE is a Python literal (a bare word is a string)")
    p.add_argument("--k", default=None, help="gains: a number or a tuple like 5,5,0 (default: Remark 5 on "
                                             "paper scenarios, else 5)")
    p.add_argument("--gamma", default=d.gamma,
                   help="adaptive learning rate(s): a number or a tuple (default 5)")
    p.add_argument("--eps", type=float, default=d.eps, help="time-to-consensus band (default 0.01)")
    p.add_argument("--method", default=d.method, help="core integration method: auto, exact, rk4")
    p.add_argument("--json", default=None, metavar="PATH", help="write JSON results")
    p.add_argument("--csv", default=None, metavar="PATH", help="write CSV results")
    p.add_argument("--plot", default=None, metavar="DIR", help="write paper-style PNG figures")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--suite", default=None, metavar="NAME",
                   help="evaluate a generalisation split instead of --scenario "
                        "(list: python -m consensus_env.suites)")
    p.add_argument("--side", default=d.side, choices=["train", "test", "both"],
                   help="side of the --suite split (default both)")
    return p


def parse_args(argv: Sequence[str] | None = None) -> EvalArgs:
    ns = build_parser().parse_args(argv)
    return EvalArgs(**vars(ns))


def parse_literal(name: str, text: str) -> Any:
    """A Python literal (``ast.literal_eval``); a bare word such as ``erdos-renyi`` is a string."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if text and all(c.isalnum() or c in "-_." for c in text) and not text[0].isdigit():
            return text
        raise InvalidParameterError(
            f"{name}: cannot parse {text!r} as a Python literal (number, tuple, list, dict, quoted string)"
        ) from None


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["KEY=VALUE", ...]`` -> ``{KEY: literal}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InvalidParameterError(f"--set: expected KEY=VALUE, got {item!r}")
        out[key] = parse_literal(f"--set {key}", value.strip())
    return out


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

POLICY_LOADERS: dict[str, PolicyLoader | str] = {
    "sb3": "training.sb3_policy:load_sb3_policy",
    "rllib": "training.rllib_train:load_rllib_policy",
    "benchmarl": "consensus_env.benchmarl.policy:load_benchmarl_policy",
}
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


# ---------------------------------------------------------------------------- statistics
def t_interval(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and the half-width of the 95% Student-t interval (``None`` for one value)."""
    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean())
    if v.size < 2:
        return mean, None
    from scipy.stats import t as student_t

    half = float(student_t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return mean, half


def summarize(scenario: str, policy: str, metrics: dict[str, np.ndarray]) -> dict[str, Any]:
    """The summary entry of one (scenario, policy) from per-seed metrics ``(N,)``."""
    n = int(metrics["final_error"].size)
    out: dict[str, Any] = {"scenario": scenario, "policy": policy, "n": n,
                           "diverged": int(np.sum(metrics["diverged"])),
                           "not_settled": int(np.sum(~np.isfinite(metrics["time_to_consensus"]))),
                           "metrics": {}}
    for name in METRIC_NAMES:
        if name == "diverged":
            continue
        vals = metrics[name][np.isfinite(metrics[name])]
        if vals.size == 0:
            out["metrics"][name] = {"mean": None, "ci95": None, "n": 0}
            continue
        mean, half = t_interval(vals)
        out["metrics"][name] = {"mean": mean, "ci95": None if half is None else [mean - half, mean + half],
                                "n": int(vals.size)}
    return out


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
        from consensus_env.suites import get_split

        return get_split(args.suite).scenarios(args.side, parse_overrides(args.set))
    known = list_scenarios()
    for name in args.scenario:
        if name not in known:
            raise InvalidParameterError(f"scenario: unknown {name!r}; known: {', '.join(known)}")
    overrides = parse_overrides(args.set)
    return [make_scenario(name, **overrides) for name in args.scenario]


def evaluate(args: EvalArgs, *, progress: Callable[[int], None] | None = None,
             record_estimates: bool = False) -> EvalResult:
    """Run every (scenario, policy) over the paired seeds. Raises ConsensusEnvError on bad input."""
    if isinstance(args.seeds, bool) or args.seeds < 1:
        raise InvalidParameterError(f"seeds: must be an int >= 1, got {args.seeds!r}")
    if args.seed < 0:
        raise InvalidParameterError(f"seed: must be >= 0, got {args.seed!r}")
    if not (math.isfinite(args.eps) and args.eps > 0):
        raise InvalidParameterError(f"eps: must be a finite number > 0, got {args.eps!r}")
    k_steps = num_steps(args.horizon, args.dt)
    for spec in args.policy:
        check_policy_spec(spec)
    scenarios = build_scenarios(args)
    seeds = list(range(args.seed, args.seed + args.seeds))
    config = {**asdict(args), "seeds_list": seeds, "overrides": parse_overrides(args.set),
              "steps": k_steps, "eps_consensus": args.eps}
    results: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    trajectories: dict[tuple[str, str], Trajectory] = {}
    for sc in scenarios:
        for spec in args.policy:
            ctx = make_context(sc, dt=args.dt, max_cycles=k_steps)
            policy = make_policy(spec, ctx, args)
            batch: BatchTrajectory = simulate_batch(
                sc, policy, horizon=args.horizon, dt=args.dt, seeds=seeds, method=args.method,
                estimate_rows=(0,) if record_estimates else None, progress=progress)
            m = batch.metrics(args.eps)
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


def default_file_mode() -> int:
    """``0o666`` minus the process umask: the mode ``open(path, "w")`` would give."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace``."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())  # complete on disk before it becomes visible
        os.chmod(tmp, default_file_mode())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


#: Bytes of the probe file that checks an output folder before the evaluation runs (one block:
#: an empty file can still be created on a full disk).
OUTPUT_PROBE_BYTES = 4096


def check_writable(path: str | os.PathLike[str], what: str, *, directory: bool = False,
                   probe_bytes: int = 0) -> None:
    """Fail early, naming ``what``, unless files can be written in ``path``'s folder (``path``
    itself with ``directory=True``; created if missing): a temporary probe of ``probe_bytes``
    bytes is written, fsync'ed and removed, so a full disk or a file-size limit fails here.

    Raises:
        InvalidParameterError: the folder cannot be created or written.
    """
    folder = Path(path) if directory else Path(path).parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".probe-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                block = b"\0" * min(max(probe_bytes, 0), 1 << 16)
                left = probe_bytes
                while left > 0:
                    f.write(block[:left])
                    left -= len(block)
                f.flush()
                os.fsync(f.fileno())
        finally:
            Path(tmp).unlink(missing_ok=True)
    except OSError as exc:
        raise InvalidParameterError(
            f"{what}: cannot write in {folder} ({exc.strerror or exc}); it must be a writable folder "
            f"with free space{f' (at least {probe_bytes} bytes)' if probe_bytes else ''}"
        ) from None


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
    for flag, target in (("--json", args.json), ("--csv", args.csv)):  # before any work
        if target:
            check_writable(target, flag, probe_bytes=OUTPUT_PROBE_BYTES)
    if args.plot:
        check_writable(args.plot, "--plot", directory=True, probe_bytes=OUTPUT_PROBE_BYTES)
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
        atomic_write_text(args.json, json.dumps(result.to_json(), indent=2, allow_nan=False, default=str))
    if args.csv:
        atomic_write_text(args.csv, to_csv(result.results))
    if args.plot:
        from training.figures import write_figures

        for path in write_figures(result.trajectories, args.plot):
            print(f"wrote {path}", file=out)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point; returns the exit status (2 on bad input, with a one-line message)."""
    args = parse_args(argv)
    try:
        run(args)
    except (ConsensusEnvError, OSError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"consensus-eval: error: {msg}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
