"""Aggregate scores over runs and tasks as Agarwal et al. (2021, "Deep RL at the edge of the
statistical precipice") define them, with stratified-bootstrap confidence intervals.

Scores of one algorithm are a mapping ``task -> (runs,)`` array (one score per training run; the
tasks may have different numbers of runs). Statistics:

* :func:`iqm`: the interquartile mean of all run-task scores pooled (25% trimmed on each side;
  ``scipy.stats.trim_mean``), rliable's ``aggregate_iqm``;
* :func:`mean_score`: the mean over tasks of each task's mean over runs, rliable's ``aggregate_mean``;
* :func:`probability_of_improvement`: ``P(X > Y)`` per task from the Mann-Whitney U statistic
  (ties count 1/2), averaged over the tasks both have;
* :func:`score_distribution`: the fraction of run-task scores above each threshold ``tau``
  (the performance profile of rliable's ``create_performance_profile``).

:func:`stratified_bootstrap` resamples the runs of each task with replacement, independently per
task (and per algorithm for a comparison), and returns percentile intervals.

Written here rather than called from rliable (whose formulas these are, and which the tests
compare against): rliable 1.2 draws its bootstrap indices from numpy's global ``np.random``
(not reproducible from a generator), needs rectangular (runs x tasks) arrays, and pins
``arch < 8``, whose 7.x releases fail to import under pandas 3.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import scipy.stats
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError

FloatArray = NDArray[np.float64]
Scores = Mapping[str, Any]  # task -> (runs,) scores
DEFAULT_REPS = 10_000


def _arrays(scores: Scores, what: str = "scores") -> dict[str, FloatArray]:
    out = {str(k): np.asarray(v, dtype=np.float64).reshape(-1) for k, v in scores.items()}
    if not out or any(v.size == 0 for v in out.values()):
        raise InvalidParameterError(f"{what}: need at least one task with at least one run")
    if any(not np.all(np.isfinite(v)) for v in out.values()):
        raise InvalidParameterError(f"{what}: must be finite")
    return out


def iqm(scores: Scores) -> float:
    """Interquartile mean of all run-task scores pooled."""
    pooled = np.concatenate(list(_arrays(scores).values()))
    return float(scipy.stats.trim_mean(pooled, proportiontocut=0.25, axis=None))


def mean_score(scores: Scores) -> float:
    """Mean over tasks of the mean over runs."""
    return float(np.mean([v.mean() for v in _arrays(scores).values()]))


def probability_of_improvement(x: Scores, y: Scores) -> float:
    """``P(X > Y)``: per task ``(#{x_i > y_j} + #{x_i = y_j} / 2) / (n_x n_y)``, averaged over the
    tasks of ``y`` (``x`` must have them all)."""
    xa, ya = _arrays(x, "x"), _arrays(y, "y")
    missing = sorted(set(ya) - set(xa))
    if missing:
        raise InvalidParameterError(f"x: has no scores on tasks {missing} of y")
    probs = []
    for task, yv in ya.items():
        xv = xa[task]
        diff = xv[:, None] - yv[None, :]
        probs.append((np.sum(diff > 0) + 0.5 * np.sum(diff == 0)) / diff.size)
    return float(np.mean(probs))


def score_distribution(scores: Scores, taus: Any) -> FloatArray:
    """Fraction of run-task scores ``> tau`` for each ``tau``, shape ``(len(taus),)``."""
    pooled = np.concatenate(list(_arrays(scores).values()))
    t = np.asarray(taus, dtype=np.float64).reshape(-1)
    return np.asarray(np.mean(pooled[None, :] > t[:, None], axis=1), dtype=np.float64)


def resample(scores: Scores, rng: np.random.Generator) -> dict[str, FloatArray]:
    """One stratified resample: each task's runs drawn with replacement (tasks in their order)."""
    return _draw(_arrays(scores), rng)


def _draw(arrays: dict[str, FloatArray], rng: np.random.Generator) -> dict[str, FloatArray]:
    return {task: v[rng.integers(0, v.size, size=v.size)] for task, v in arrays.items()}


def stratified_bootstrap(statistic: Callable[..., Any], *samples: Scores, reps: int = DEFAULT_REPS,
                         seed: int = 0, size: float = 0.95) -> tuple[FloatArray, FloatArray]:
    """Point estimate ``statistic(*samples)`` and its percentile interval ``(2, ...)`` (lower, upper)
    from ``reps`` stratified resamples of every sample (independently), drawn from
    ``np.random.default_rng(seed)``: for each replicate, the samples in order, each task in order."""
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise InvalidParameterError(f"reps: must be an int >= 1, got {reps!r}")
    if not 0 < size < 1:
        raise InvalidParameterError(f"size: must be in (0, 1), got {size!r}")
    arrays = [_arrays(s) for s in samples]
    point = np.asarray(statistic(*arrays), dtype=np.float64)
    rng = np.random.default_rng(seed)
    stats = np.empty((reps, *point.shape))
    for i in range(reps):
        stats[i] = statistic(*[_draw(a, rng) for a in arrays])  # validated once, above
    alpha = 100.0 * (1.0 - size) / 2.0
    lo, hi = np.percentile(stats, [alpha, 100.0 - alpha], axis=0)
    return point, np.stack([lo, hi])
