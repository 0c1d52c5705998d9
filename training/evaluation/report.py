"""The training report: the learned policy against ``adaptive``, ``oracle`` and ``zero``.

Every number comes from :func:`training.evaluation.evaluate.evaluate` — the code path of
``consensus-eval`` — with paired seeds (every policy sees the same instances), and the report
states the exact ``consensus-eval`` command that reproduces each split. Two splits:

* ``train``: the training scenario and overrides, at the training ``dt`` and episode length;
* ``heldout``: what :func:`heldout_eval_args` defines (the one definition of a run's held-out
  evaluation): ``--heldout-scenario`` / ``--heldout-set`` when given; else the test side of the
  ``--suite`` split (:mod:`consensus_env.suites`); else the training scenario with twice the
  agents and the coefficient ranges widened by half on each side.

For each scenario the learned policy is compared with the adaptive controller on the paired
per-seed differences ``learned - adaptive``: their mean with a 95% t-interval, and an exact
two-sided sign test (the t-interval alone misleads on heavy-tailed differences). *better*
when the interval lies below 0 or the sign test rejects at 5% with more seeds won; *worse*
symmetrically; *mixed* when the two disagree; else *no significant difference*. Diverged runs
count (their metrics are those of the frozen state). A deterministic scenario (the paper
cases) draws the same instance for every seed, so its seeds are one run repeated.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from baselines import ControlContext, Policy
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from consensus_env.scenarios import make_scenario
from consensus_env.suites import override_strings
from training import cli
from training.args import (
    EvalArgs,
    ReportArgs,
    TrainArgs,
    command_line,
    parse,
    parse_overrides,
    read_json,
    train_args_from_json,
)
from training.checkpoint import POLICY_DIR
from training.evaluation.evaluate import build_scenarios, evaluate
from training.evaluation.stats import format_interval, paired_comparison
from training.files import write_text

BASELINES: tuple[str, ...] = ("adaptive", "oracle", "zero")
#: The policy spec of the in-memory model in :func:`evaluate_learned`.
CURRENT = "train:current"


def eval_args(*, policies: Sequence[str], seeds: Sequence[int], horizon: float, dt: float,
              scenarios: Sequence[str] = (), sets: Sequence[str] = (), suite: str | None = None,
              side: str = "test") -> EvalArgs:
    """The ``consensus-eval`` arguments of one split (``seeds`` consecutive): ``scenarios`` with
    ``sets``, or the ``side`` of the generalisation split ``suite``."""
    seeds = list(seeds)
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise InvalidParameterError(f"seeds: must be consecutive, got {seeds}")
    return EvalArgs(scenario=list(scenarios), policy=list(policies), seeds=len(seeds), seed=seeds[0],
                    horizon=float(horizon), dt=float(dt), set=list(sets), progress=False, suite=suite,
                    side=side if suite else "both")


def eval_command(ea: EvalArgs) -> str:
    """The ``consensus-eval`` command line of :class:`EvalArgs` ``ea``."""
    where = ["--suite", ea.suite, "--side", ea.side] if ea.suite else ["--scenario", *ea.scenario]
    parts = [*where, "--policy", *ea.policy, "--seeds", str(ea.seeds),
             "--seed", str(ea.seed), "--horizon", repr(ea.horizon), "--dt", repr(ea.dt)]
    for s in ea.set:
        parts += ["--set", s]
    return "consensus-eval " + shlex.join(parts)


def heldout_eval_args(args: TrainArgs, *, policies: Sequence[str], seeds: Sequence[int]) -> EvalArgs:
    """The held-out split of a run, as ``consensus-eval`` arguments: ``--heldout-scenario`` /
    ``--heldout-set`` if given; else the test side of the ``--suite`` split; else the training
    scenario with random coefficients in ranges widened by half on each side and, for a graph
    family, twice the agents."""
    horizon, dt = args.dt * args.max_cycles, args.dt
    if args.heldout_scenario or args.heldout_set:
        parse_overrides(args.heldout_set, "--heldout-set")
        return eval_args(scenarios=list(args.heldout_scenario) or [args.scenario], sets=args.heldout_set,
                         policies=policies, seeds=seeds, horizon=horizon, dt=dt)
    if args.suite:
        return eval_args(suite=args.suite, side="test", policies=policies, seeds=seeds, horizon=horizon,
                         dt=dt)
    ov = parse_overrides(args.set)
    sc = make_scenario(args.scenario, **ov)
    new: dict[str, Any] = dict(ov)
    if sc.alpha is not None or sc.beta is not None or sc.x0 is not None:
        new.update(alpha=None, beta=None, x0=None)
    for key in ("alpha_range", "beta_range"):
        lo, hi = getattr(sc, key)
        new[key] = (round(lo * 0.5, 6), round(hi * 1.5, 6))
    if sc.graph.name != "custom":
        new["n_agents"] = 2 * sc.n_agents
    return eval_args(scenarios=[args.scenario], sets=override_strings(new), policies=policies, seeds=seeds,
                     horizon=horizon, dt=dt)


def train_eval_args(args: TrainArgs, *, policies: Sequence[str], seeds: Sequence[int]) -> EvalArgs:
    """The training split of a run: its scenario and overrides, its ``dt`` and episode length."""
    return eval_args(scenarios=[args.scenario], sets=args.set, policies=policies, seeds=seeds,
                     horizon=args.dt * args.max_cycles, dt=args.dt)


def report_seeds(args: TrainArgs) -> list[int]:
    return list(range(args.report_seed_offset, args.report_seed_offset + args.report_seeds))


def check_splits(args: TrainArgs) -> None:
    """Build the report's scenarios (train and held-out): a bad ``--heldout-*`` fails here, before
    any training."""
    build_scenarios(train_eval_args(args, policies=BASELINES, seeds=report_seeds(args)))
    try:
        build_scenarios(heldout_eval_args(args, policies=BASELINES, seeds=report_seeds(args)))
    except ConsensusEnvError as exc:
        raise InvalidParameterError(f"--heldout-scenario / --heldout-set: {exc}") from None


def evaluate_learned(args: TrainArgs, make: Callable[[ControlContext], Policy], *, seeds: Sequence[int],
                     baselines: Sequence[str] = ("adaptive",)) -> dict[str, dict[str, float]]:
    """Evaluate an in-memory policy (``make(env) -> policy``) and ``baselines`` on the training
    scenario through ``consensus-eval``'s :func:`evaluate`; returns ``{"learned" | baseline:
    {metric: mean, "diverged": count}}``."""
    ea = train_eval_args(args, policies=[CURRENT, *baselines], seeds=seeds)
    res = evaluate(ea, policies={CURRENT: make})
    out: dict[str, dict[str, float]] = {}
    for entry in res.summary:
        name = "learned" if entry["policy"] == CURRENT else entry["policy"]
        out[name] = {k: v["mean"] for k, v in entry["metrics"].items()}
        out[name]["diverged"] = entry["diverged"]
    return out


def run_split(name: str, policy_spec: str, ea: EvalArgs) -> dict[str, Any]:
    """One split: evaluate learned + baselines; if the model cannot act there (e.g. a larger
    maximum degree), the baselines alone and the reason."""
    scenarios = build_scenarios(ea)
    split: dict[str, Any] = {"name": name, "command": eval_command(ea),
                             "scenarios": [sc.name for sc in scenarios], "set": list(ea.set),
                             "seeds": list(range(ea.seed, ea.seed + ea.seeds)),
                             "horizon": ea.horizon, "dt": ea.dt}
    if ea.suite:
        split.update(suite=ea.suite, side=ea.side)
    try:
        res = evaluate(ea)
    except InvalidParameterError as exc:
        split["learned_error"] = str(exc)
        ea.policy = [p for p in ea.policy if p != policy_spec]
        split["command"] = eval_command(ea)
        res = evaluate(ea)
    split["deterministic"] = [sc.name for sc in scenarios if sc.deterministic]
    split["summary"] = res.summary
    # per-seed metrics (the final states are left out: they are in a consensus-eval --json run)
    split["results"] = [{k: v for k, v in r.items() if k != "final_x"} for r in res.results]
    split["comparison"] = ([] if "learned_error" in split else
                           paired_comparison(res.results, policy_spec, "adaptive", split["deterministic"]))
    return split


def build_report(args: TrainArgs, bundle: Path, training: dict[str, Any], prefix: str = "sb3"
                 ) -> dict[str, Any]:
    """The report dict (what ``report.json`` holds); the policy is ``PREFIX:bundle``."""
    spec = f"{prefix}:{bundle}"
    policies, seeds = [spec, *BASELINES], report_seeds(args)
    splits = [run_split("train", spec, train_eval_args(args, policies=policies, seeds=seeds)),
              run_split("heldout", spec, heldout_eval_args(args, policies=policies, seeds=seeds))]
    return {"format": 1, "policy": spec, "algo": args.algo, "train_command": command_line(args),
            "training": training, "splits": splits,
            "note": ("learned = the trained policy (deterministic); adaptive = the paper's controller "
                     "(6)-(8) with consensus-eval's default gains (k = (5, 5, 0) on the paper cases, else 5; "
                     "gamma = 5), not tuned per scenario: under time-varying coefficients a larger gamma "
                     "shrinks its error (Theorem 1, Remark 4), so rerun a split's command with --gamma "
                     "before concluding that a learned policy beats it; oracle = privileged (true "
                     "coefficients); "
                     "zero = open loop. Values: mean and 95% t-interval over paired seeds.")}


def to_markdown(report: dict[str, Any]) -> str:
    """``report.md``: one table per split, then the paired verdicts against the adaptive controller."""
    tr = report["training"]
    lines = [f"# Training report: {report['policy']}", "",
             f"Trained with `{report['train_command']}`", "",
             f"{tr['timesteps']} timesteps ({tr['env_steps']} env-steps, {tr['agent_steps']} agent-steps) in "
             f"{tr['wall_s']:.0f} s on {tr['cpu_count']} CPU core(s): {tr['env_steps_per_s']:.0f} "
             f"env-steps/s, {tr['agent_steps_per_s']:.0f} agent-steps/s.", "", report["note"], ""]
    for split in report["splits"]:
        lines += [f"## Split `{split['name']}`: {', '.join(split['scenarios'])}"
                  + (f" with {' '.join(split['set'])}" if split["set"] else ""), "",
                  f"Reproduce: `{split['command']}`", ""]
        if "learned_error" in split:
            lines += [f"**The learned policy cannot act here:** {split['learned_error']}", ""]
        if split.get("deterministic"):
            same = ", ".join(split["deterministic"])
            lines += [f"Deterministic (every seed is the same instance): {same}.", ""]
        lines += ["| scenario | policy | final error | tracking ISE | diverged |", "|---|---|---|---|---|"]
        for e in split["summary"]:
            pol = "learned" if e["policy"] == report["policy"] else e["policy"]
            lines.append(f"| {e['scenario']} | {pol} | {format_interval(e['metrics']['final_error'])} | "
                         f"{format_interval(e['metrics']['tracking_ise'])} | {e['diverged']}/{e['n']} |")
        lines.append("")
        for c in split["comparison"]:
            ci = "" if c["ci95"] is None else f" [{c['ci95'][0]:.3g}, {c['ci95'][1]:.3g}]"
            word = {"better": "**beats**", "worse": "**loses to**", "mixed": "is mixed against"}.get(
                c["verdict"], "does not differ significantly from")
            if c["deterministic"]:
                word = {"equal": "equals"}.get(c["verdict"], word)
                lines.append(f"- {c['scenario']}, {c['metric']}: learned {word} adaptive "
                             f"(learned − adaptive = {c['mean_diff']:.3g}; one deterministic instance)")
                continue
            lines.append(f"- {c['scenario']}, {c['metric']}: learned {word} adaptive "
                         f"(learned − adaptive = {c['mean_diff']:.3g}{ci}; learned lower on "
                         f"{c['learned_wins']}/{c['n']} seeds, sign test p = {c['sign_test_p']:.2g})")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def write_report(args: TrainArgs, bundle: Path, training: dict[str, Any], prefix: str = "sb3"
                 ) -> dict[str, Any]:
    """Write ``OUT/report.json`` and ``OUT/report.md``; returns the report."""
    report = build_report(args, bundle, training, prefix)
    out = Path(args.out_dir)
    write_text(out / "report.json", json.dumps(report, indent=1, allow_nan=False, default=str) + "\n")
    write_text(out / "report.md", to_markdown(report))
    for name in ("report.json", "report.md"):
        os.chmod(out / name, 0o644)
    return report


def benchmark_table(reports: Sequence[str | Path], policies: Sequence[str] = ("learned", "adaptive", "zero")
                    ) -> str:
    """The benchmark table (markdown) from ``report.json`` files: per task, split and scenario,
    final error and tracking ISE of each policy, mean [95% interval] over the seeds."""
    head = "| task | split | scenario | policy | final error | tracking ISE | diverged |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for path in reports:
        rep = read_json(Path(path), "--table")
        task = Path(path).parent.name
        for split in rep["splits"]:
            for e in split["summary"]:
                name = "learned" if e["policy"] == rep["policy"] else e["policy"]
                if name not in policies:
                    continue
                m = e["metrics"]
                fe, ise = format_interval(m["final_error"]), format_interval(m["tracking_ise"])
                lines.append(f"| {task} | {split['name']} | {e['scenario']} | {name} | {fe} | {ise} | "
                             f"{e['diverged']}/{e['n']} |")
            if "learned_error" in split:
                lines.append(f"| {task} | {split['name']} | {', '.join(split['scenarios'])} | learned | "
                             f"cannot act: {split['learned_error'][:60]}... | | |")
    return "\n".join(lines)


PROG = "python -m training.evaluation.report"


def main(argv: Sequence[str] | None = None) -> int:
    """Rewrite a run's report from its args.json, train.json and final policy."""
    ns = parse(ReportArgs, argv, PROG, main.__doc__)

    def body() -> None:
        out = Path(ns.out)
        args = train_args_from_json(read_json(out / "args.json", "args.json"), str(out / "args.json"))
        args.out = str(out)
        args.validate()
        training = read_json(out / "train.json", "train.json")
        if not isinstance(training, dict):
            raise InvalidParameterError(f"{out / 'train.json'}: not the train.json of a consensus-train run")
        prefix = "rllib" if training.get("framework") == "rllib" else "sb3"
        write_report(args, out / POLICY_DIR, training, prefix)
        print((out / "report.md").read_text(encoding="utf-8"))

    return cli.run(PROG, body)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
