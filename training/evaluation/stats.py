"""Statistics of evaluation runs: 95% t-intervals over seeds, paired comparisons, their text.

Every summary is over paired seeds: seed ``s`` draws the same instance for every policy, so a
comparison of two policies works on per-seed differences.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import binomtest
from scipy.stats import t as student_t

from consensus_env.simulate import METRIC_NAMES

#: Metrics of the paired comparisons of a learned policy with the adaptive controller.
COMPARED: tuple[str, ...] = ("final_error", "tracking_ise")


def t_interval(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and the half-width of the 95% Student-t interval (``None`` for one value)."""
    v = np.asarray(values, dtype=np.float64)
    mean = float(v.mean())
    if v.size < 2:
        return mean, None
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


def paired_comparison(results: Sequence[dict[str, Any]], learned: str, other: str,
                      deterministic: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Per scenario and metric: ``learned - other`` over paired seeds, mean, 95% interval, exact
    two-sided sign test and verdict. *better* when the interval lies below 0 or the sign test
    rejects at 5% with more seeds won; *worse* symmetrically; *mixed* when the two disagree; else
    *no significant difference*. A ``deterministic`` scenario has one instance: its verdict is the
    sign of the single difference, with no interval or test."""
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


def format_interval(stat: dict[str, Any]) -> str:
    """``mean [low, high]`` of a summary statistic (the mean alone without an interval or when the
    interval has no width; ``never`` without a mean)."""
    if stat["mean"] is None:
        return "never"
    if stat["ci95"] is None or stat["ci95"][1] - stat["ci95"][0] <= 1e-12 * max(1.0, abs(stat["mean"])):
        return f"{stat['mean']:.3g}"
    return f"{stat['mean']:.3g} [{stat['ci95'][0]:.3g}, {stat['ci95'][1]:.3g}]"
