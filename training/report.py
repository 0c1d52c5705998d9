"""The training report: the learned policy against ``adaptive``, ``oracle`` and ``zero``.

Every number comes from :func:`training.evaluate.evaluate` — the code path of
``consensus-eval`` — with paired seeds (every policy sees the same instances), and the report
states the exact ``consensus-eval`` command that reproduces each split. Two splits:

* ``train``: the training scenario and overrides, at the training ``dt`` and episode length;
* ``heldout``: other graphs / larger coefficient ranges / other ``n`` (``--heldout-scenario``,
  ``--heldout-set``; by default the training scenario with twice the agents and the coefficient
  ranges widened by half on each side).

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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.errors import InvalidParameterError

BASELINES: tuple[str, ...] = ("adaptive", "oracle", "zero")
COMPARED: tuple[str, ...] = ("final_error", "tracking_ise")
_CURRENT: dict[str, Callable[[Any], Any]] = {}


def _current_loader(spec: str, env: Any) -> Any:
    key = spec.partition(":")[2]
    try:
        return _CURRENT[key](env)
    except KeyError:
        raise InvalidParameterError(f"policy: {spec}: no in-memory policy under that name") from None


def eval_args(*, scenarios: Sequence[str], sets: Sequence[str], policies: Sequence[str], seeds: Sequence[int],
              horizon: float, dt: float) -> Any:
    """The ``consensus-eval`` arguments of one split (``seeds`` consecutive)."""
    from training.evaluate import EvalArgs

    seeds = list(seeds)
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise InvalidParameterError(f"seeds: must be consecutive, got {seeds}")
    return EvalArgs(scenario=list(scenarios), policy=list(policies), seeds=len(seeds), seed=seeds[0],
                    horizon=float(horizon), dt=float(dt), set=list(sets), progress=False)


def eval_command(ea: Any) -> str:
    """The ``consensus-eval`` command line of :class:`EvalArgs` ``ea``."""
    parts = ["--scenario", *ea.scenario, "--policy", *ea.policy, "--seeds", str(ea.seeds),
             "--seed", str(ea.seed), "--horizon", repr(ea.horizon), "--dt", repr(ea.dt)]
    for s in ea.set:
        parts += ["--set", s]
    return "consensus-eval " + shlex.join(parts)


def evaluate_learned(args: Any, make: Callable[[Any], Any], *, seeds: Sequence[int],
                     baselines: Sequence[str] = ("adaptive",)) -> dict[str, dict[str, float]]:
    """Evaluate an in-memory policy (``make(env) -> policy``) and ``baselines`` on the training
    scenario through ``consensus-eval``'s :func:`evaluate`; returns ``{"learned" | baseline:
    {metric: mean, "diverged": count}}``."""
    from training import evaluate as ev

    _CURRENT["current"] = make
    ev.register_policy_loader("train", _current_loader)
    ea = eval_args(scenarios=[args.scenario], sets=args.set, policies=["train:current", *baselines],
                   seeds=seeds, horizon=args.dt * args.max_cycles, dt=args.dt)
    res = ev.evaluate(ea)
    out: dict[str, dict[str, float]] = {}
    for entry in res.summary:
        name = "learned" if entry["policy"] == "train:current" else entry["policy"]
        out[name] = {k: v["mean"] for k, v in entry["metrics"].items()}
        out[name]["diverged"] = entry["diverged"]
    return out


def default_heldout(args: Any) -> tuple[list[str], list[str]]:
    """Held-out scenarios and overrides: ``--heldout-*`` if given, else the training scenario
    with random coefficients in ranges widened by half on each side and, for a graph family,
    twice the agents."""
    from consensus_env.scenarios import make_scenario
    from training.evaluate import parse_overrides

    scenarios = list(args.heldout_scenario) or [args.scenario]
    if args.heldout_set or args.heldout_scenario:
        return scenarios, list(args.heldout_set)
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
    return scenarios, [f"{k}={v!r}" for k, v in new.items()]


def paired_comparison(results: Sequence[dict[str, Any]], learned: str, other: str,
                      deterministic: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Per scenario and metric: ``learned - other`` over paired seeds, mean, 95% interval, sign
    test and verdict. A ``deterministic`` scenario has one instance: its verdict is the sign of
    the single difference, with no interval or test."""
    from scipy.stats import binomtest

    from training.evaluate import t_interval

    by: dict[tuple[str, str, int], dict[str, Any]] = {
        (r["scenario"], r["policy"], r["seed"]): r for r in results}
    out = []
    for scenario in dict.fromkeys(r["scenario"] for r in results):
        seeds = sorted(s for (sc, p, s) in by if sc == scenario and p == learned)
        if scenario in deterministic:
            seeds = seeds[:1]
        for metric in COMPARED:
            d = np.array([by[(scenario, learned, s)]["metrics"][metric]
                          - by[(scenario, other, s)]["metrics"][metric] for s in seeds])
            wins, losses = int(np.sum(d < 0)), int(np.sum(d > 0))
            entry: dict[str, Any] = {"scenario": scenario, "metric": metric, "versus": other,
                                     "n": int(d.size), "learned_wins": wins, "learned_losses": losses,
                                     "deterministic": scenario in deterministic}
            if scenario in deterministic:
                entry.update(mean_diff=float(d[0]), ci95=None, sign_test_p=None,
                             verdict="better" if d[0] < 0 else "worse" if d[0] > 0 else "equal")
                out.append(entry)
                continue
            mean, half = t_interval(d.tolist())
            lo, hi = (mean, mean) if half is None else (mean - half, mean + half)
            p_sign = float(binomtest(wins, wins + losses, 0.5).pvalue) if wins + losses else 1.0
            t_verdict = "better" if hi < 0 else "worse" if lo > 0 else None
            s_verdict = (None if p_sign >= 0.05 else "better" if wins > losses else "worse")
            if t_verdict and s_verdict and t_verdict != s_verdict:
                verdict = "mixed"
            else:
                verdict = t_verdict or s_verdict or "no significant difference"
            entry.update(mean_diff=mean, ci95=None if half is None else [lo, hi], sign_test_p=p_sign,
                         verdict=verdict)
            out.append(entry)
    return out


def run_split(name: str, policy_spec: str, scenarios: Sequence[str], sets: Sequence[str],
              seeds: Sequence[int], horizon: float, dt: float) -> dict[str, Any]:
    """One split: evaluate learned + baselines; if the model cannot act there (e.g. a larger
    maximum degree), the baselines alone and the reason."""
    from training import evaluate as ev

    ea = eval_args(scenarios=scenarios, sets=sets, policies=[policy_spec, *BASELINES], seeds=seeds,
                   horizon=horizon, dt=dt)
    split: dict[str, Any] = {"name": name, "command": eval_command(ea), "scenarios": list(scenarios),
                             "set": list(sets), "seeds": list(seeds), "horizon": horizon, "dt": dt}
    try:
        res = ev.evaluate(ea)
    except InvalidParameterError as exc:
        split["learned_error"] = str(exc)
        ea.policy = list(BASELINES)
        split["command"] = eval_command(ea)
        res = ev.evaluate(ea)
    from consensus_env.scenarios import make_scenario
    from training.evaluate import parse_overrides

    ov = parse_overrides(sets)
    split["deterministic"] = [name for name in scenarios if make_scenario(name, **ov).deterministic]
    split["summary"] = res.summary
    # per-seed metrics (the final states are left out: they are in a consensus-eval --json run)
    split["results"] = [{k: v for k, v in r.items() if k != "final_x"} for r in res.results]
    split["comparison"] = ([] if "learned_error" in split else
                           paired_comparison(res.results, policy_spec, "adaptive", split["deterministic"]))
    return split


def build_report(args: Any, bundle: Path, training: dict[str, Any], prefix: str = "sb3") -> dict[str, Any]:
    """The report dict (what ``report.json`` holds); the policy is ``PREFIX:bundle``."""
    from training.train import command_line

    spec = f"{prefix}:{bundle}"
    seeds = list(range(args.report_seed_offset, args.report_seed_offset + args.report_seeds))
    horizon = args.dt * args.max_cycles
    held_sc, held_set = default_heldout(args)
    splits = [run_split("train", spec, [args.scenario], args.set, seeds, horizon, args.dt),
              run_split("heldout", spec, held_sc, held_set, seeds, horizon, args.dt)]
    return {"format": 1, "policy": spec, "algo": args.algo, "train_command": command_line(args),
            "training": training, "splits": splits,
            "note": ("learned = the trained policy (deterministic); adaptive = the paper's controller "
                     "(6)-(8) with consensus-eval's default gains (k = (5, 5, 0) on the paper cases, else 5; "
                     "gamma = 5), not tuned per scenario: under time-varying coefficients a larger gamma "
                     "shrinks its error (Theorem 1, Remark 4), so rerun a split's command with --gamma "
                     "before concluding that a learned policy beats it; oracle = privileged (true "
                     "coefficients); "
                     "zero = open loop. Values: mean and 95% t-interval over paired seeds.")}


def _cell(stat: dict[str, Any]) -> str:
    if stat["mean"] is None:
        return "never"
    if stat["ci95"] is None or stat["ci95"][1] - stat["ci95"][0] <= 1e-12 * max(1.0, abs(stat["mean"])):
        return f"{stat['mean']:.3g}"
    return f"{stat['mean']:.3g} [{stat['ci95'][0]:.3g}, {stat['ci95'][1]:.3g}]"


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
            lines.append(f"| {e['scenario']} | {pol} | {_cell(e['metrics']['final_error'])} | "
                         f"{_cell(e['metrics']['tracking_ise'])} | {e['diverged']}/{e['n']} |")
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


def write_report(args: Any, bundle: Path, training: dict[str, Any], prefix: str = "sb3") -> dict[str, Any]:
    """Write ``OUT/report.json`` and ``OUT/report.md``; returns the report."""
    from training.evaluate import atomic_write_text

    report = build_report(args, bundle, training, prefix)
    out = Path(args.out_dir)
    atomic_write_text(out / "report.json", json.dumps(report, indent=1, allow_nan=False, default=str) + "\n")
    atomic_write_text(out / "report.md", to_markdown(report))
    for name in ("report.json", "report.md"):
        os.chmod(out / name, 0o644)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m training.report OUT``: rewrite OUT's report from its args, train.json and final/."""
    import argparse
    import sys

    from training.train import TrainArgs

    p = argparse.ArgumentParser(prog="python -m training.report", description=main.__doc__)
    p.add_argument("out", help="a consensus-train run directory")
    ns = p.parse_args(argv)
    out = Path(ns.out)
    try:
        args = TrainArgs(**json.loads((out / "args.json").read_text(encoding="utf-8")))
        args.out = str(out)
        training = json.loads((out / "train.json").read_text(encoding="utf-8"))
        prefix = "rllib" if training.get("framework") == "rllib" else "sb3"
        if prefix == "rllib":
            from training import evaluate
            from training.rllib_train import FINAL_DIR, load_rllib_policy

            evaluate.register_policy_loader("rllib", load_rllib_policy)
            bundle = out / FINAL_DIR
        else:
            bundle = out / "final"
        write_report(args, bundle, training, prefix)
    except (OSError, ValueError, TypeError) as exc:
        print(f"training.report: error: {exc}", file=sys.stderr)
        return 2
    print((out / "report.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
