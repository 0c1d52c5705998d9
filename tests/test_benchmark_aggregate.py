"""The aggregate statistics against rliable's implementation (when installed) and against slow
references written from Agarwal et al. (2021)'s definitions."""

from __future__ import annotations

import numpy as np
import pytest

from consensus_env.benchmark import aggregate as agg
from consensus_env.errors import InvalidParameterError


def scores_matrix(rng: np.random.Generator, runs: int = 5, tasks: int = 4, shift: float = 0.0) -> np.ndarray:
    return rng.normal(1.0 + shift, 0.4, size=(runs, tasks))


def as_dict(m: np.ndarray) -> dict[str, np.ndarray]:
    return {f"t{j}": m[:, j] for j in range(m.shape[1])}


def slow_iqm(values: list[float]) -> float:
    """Sort, drop the lowest and highest quarter (floor(n/4) values each), average the rest."""
    v = sorted(values)
    cut = len(v) // 4
    kept = v[cut:len(v) - cut]
    return sum(kept) / len(kept)


def test_point_estimates_match_the_definitions(rng: np.random.Generator) -> None:
    x, y = scores_matrix(rng), scores_matrix(rng, runs=3, shift=-0.2)
    assert agg.iqm(as_dict(x)) == pytest.approx(slow_iqm(x.ravel().tolist()), abs=1e-12)
    assert agg.mean_score(as_dict(x)) == pytest.approx(x.mean(axis=0).mean(), abs=1e-12)
    probs = []
    for j in range(x.shape[1]):
        wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x[:, j] for b in y[:, j])
        probs.append(wins / (x.shape[0] * y.shape[0]))
    assert agg.probability_of_improvement(as_dict(x), as_dict(y)) == pytest.approx(np.mean(probs), abs=1e-12)
    # ties count a half: against a constant reference equal to a score
    assert agg.probability_of_improvement({"a": [1.0, 2.0]}, {"a": [1.0]}) == 0.75
    taus = np.array([-1.0, 1.0, 5.0])
    np.testing.assert_allclose(agg.score_distribution(as_dict(x), taus), [(x > t).mean() for t in taus])


def test_against_rliable(rng: np.random.Generator) -> None:
    metrics = pytest.importorskip("rliable.metrics")
    x, y = scores_matrix(rng, runs=7, tasks=5), scores_matrix(rng, runs=6, tasks=5, shift=0.1)
    assert agg.iqm(as_dict(x)) == pytest.approx(metrics.aggregate_iqm(x), abs=1e-12)
    assert agg.mean_score(as_dict(x)) == pytest.approx(metrics.aggregate_mean(x), abs=1e-12)
    assert agg.probability_of_improvement(as_dict(x), as_dict(y)) == pytest.approx(
        metrics.probability_of_improvement(x, y), abs=1e-12)
    library = pytest.importorskip("rliable.library")
    np.random.seed(0)  # noqa: NPY002  (rliable draws its bootstrap indices from the global generator)
    _, theirs = library.get_interval_estimates({"x": x}, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                               reps=1500)
    _, ours = agg.stratified_bootstrap(agg.iqm, as_dict(x), reps=1500, seed=1)
    np.testing.assert_allclose(ours, theirs["x"][:, 0], atol=0.05)  # two Monte Carlo estimates


def test_stratified_bootstrap_resamples_runs_within_tasks(rng: np.random.Generator) -> None:
    scores = {"a": [0.0, 1.0, 2.0], "b": [10.0, 20.0]}  # unequal numbers of runs are fine
    point, ci = agg.stratified_bootstrap(agg.mean_score, scores, reps=300, seed=3)
    # the slow reference: the same generator, task by task, replicate by replicate
    g = np.random.default_rng(3)
    stats = []
    for _ in range(300):
        a = np.asarray(scores["a"])[g.integers(0, 3, size=3)]
        b = np.asarray(scores["b"])[g.integers(0, 2, size=2)]
        stats.append((a.mean() + b.mean()) / 2)
    assert point == pytest.approx(8.0)
    np.testing.assert_allclose(ci, np.percentile(stats, [2.5, 97.5]))
    # every resample keeps each task's own values: the interval stays inside their range of means
    assert 5.0 <= ci[0] <= ci[1] <= 11.0
    again = agg.stratified_bootstrap(agg.mean_score, scores, reps=300, seed=3)
    np.testing.assert_array_equal(again[1], ci)  # reproducible from the seed


def test_bootstrap_interval_covers_the_truth_usually() -> None:
    """Coverage of the mean's interval over repeated experiments of 10 runs x 3 tasks."""
    g = np.random.default_rng(11)
    hits = 0
    for k in range(40):
        m = g.normal(0.5, 1.0, size=(10, 3))
        _, ci = agg.stratified_bootstrap(agg.mean_score, as_dict(m), reps=300, seed=k)
        hits += ci[0] <= 0.5 <= ci[1]
    assert hits >= 32  # nominal 95% (percentile intervals undercover a little for 10 runs)


def test_bad_input() -> None:
    with pytest.raises(InvalidParameterError, match="scores"):
        agg.iqm({})
    with pytest.raises(InvalidParameterError, match="finite"):
        agg.mean_score({"a": [np.nan]})
    with pytest.raises(InvalidParameterError, match="tasks"):
        agg.probability_of_improvement({"a": [1.0]}, {"b": [1.0]})
    with pytest.raises(InvalidParameterError, match="reps"):
        agg.stratified_bootstrap(agg.iqm, {"a": [1.0]}, reps=0)
