"""Coefficient models: ranges of the draws, antagonistic fraction, time-variation formulas and bounds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from consensus_env.coefficients import (
    SMOOTH_RANDOM_MODES,
    CoefficientBatch,
    CoefficientSample,
    sample_coefficients,
)
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph, make_graph

GRAPH = make_graph("erdos-renyi", 12, seed=4, p=0.4)


def draw(rng: np.random.Generator, graph: Graph = GRAPH, **kw: Any) -> CoefficientSample:
    args: dict[str, Any] = {"alpha": None, "beta": None, "alpha_range": (0.5, 1.5), "beta_range": (0.5, 1.5),
            "antagonistic_fraction": 0.0, "variation": "constant", "frequency": 1.0}
    args.update(kw)
    return sample_coefficients(rng, graph, **args)


def test_draws_lie_in_documented_ranges() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        c = draw(rng, alpha_range=(0.8, 1.3), beta_range=(0.2, 0.9))
        ratio = c.alpha_bar / GRAPH.degrees  # alpha_i = d_i U(alpha_range)
        assert np.all((ratio >= 0.8) & (ratio <= 1.3))
        assert np.all((c.beta_bar >= 0.2) & (c.beta_bar <= 0.9))
        assert c.alpha_bar.shape == (GRAPH.n,) and c.beta_bar.shape == (GRAPH.num_directed_edges,)
        # independent per direction: beta_ij != beta_ji on every edge (probability one)
        assert np.all(c.beta_bar != c.beta_bar[GRAPH.reverse_edge])


def test_draws_fill_the_range() -> None:
    """Not a constant: over many draws the values spread across the range."""
    rng = np.random.default_rng(1)
    ratios = np.concatenate([draw(rng).alpha_bar / GRAPH.degrees for _ in range(40)])
    betas = np.concatenate([draw(rng).beta_bar for _ in range(40)])
    for v in (ratios, betas):
        assert v.min() < 0.55 and v.max() > 1.45
        assert abs(v.mean() - 1.0) < 0.03


def test_fixed_values_pass_through() -> None:
    g = make_graph("line", 3)
    c = draw(np.random.default_rng(0), g, alpha=np.array([1.0, 2.0, 1.0]), beta=np.array([1.0, 0.1, 1, 1]))
    np.testing.assert_array_equal(c.alpha_bar, [1.0, 2.0, 1.0])
    np.testing.assert_array_equal(c.beta_bar, [1.0, 0.1, 1.0, 1.0])


def test_same_seed_same_draw_other_seed_differs() -> None:
    a = draw(np.random.default_rng(9), variation="smooth-random")
    b = draw(np.random.default_rng(9), variation="smooth-random")
    c = draw(np.random.default_rng(10), variation="smooth-random")
    for name in ("alpha_bar", "beta_bar", "omega", "weight", "phase_alpha", "phase_beta"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.beta_bar, c.beta_bar)


@pytest.mark.parametrize("fraction", [0.1, 0.3, 0.75])
def test_antagonistic_fraction(fraction: float) -> None:
    g = make_graph("complete", 30)  # 435 undirected edges
    rng = np.random.default_rng(2)
    negatives = 0
    draws = 8
    for _ in range(draws):
        c = draw(rng, g, antagonistic_fraction=fraction)
        neg = c.beta_bar < 0
        # both directions of an antagonistic edge are negative, the others positive
        np.testing.assert_array_equal(neg, neg[g.reverse_edge])
        negatives += int(neg.sum()) // 2
    total = draws * g.m
    sigma = np.sqrt(fraction * (1 - fraction) / total)
    assert abs(negatives / total - fraction) < 4 * sigma


def test_antagonistic_extremes() -> None:
    rng = np.random.default_rng(3)
    assert np.all(draw(rng, antagonistic_fraction=0.0).beta_bar > 0)
    c = draw(rng, antagonistic_fraction=1.0)
    assert np.all(c.beta_bar < 0)
    assert np.all((-c.beta_bar >= 0.5) & (-c.beta_bar <= 1.5))


def batch_of(c: CoefficientSample, variation: str, amplitude: float, graph: Graph = GRAPH,
             dtype: Any = np.float64) -> CoefficientBatch:
    b = CoefficientBatch(1, graph, variation, amplitude, dtype)
    b.assign(np.array([0]), [c])
    return b


@pytest.mark.parametrize("variation", ["sinusoidal", "smooth-random"])
def test_time_variation_formula_and_bounds(variation: str) -> None:
    rng = np.random.default_rng(5)
    omega_max, amp = 2.0, 0.4
    c = draw(rng, variation=variation, frequency=omega_max)
    k = 1 if variation == "sinusoidal" else SMOOTH_RANDOM_MODES
    assert c.omega.shape == (k,) and c.phase_alpha.shape == (GRAPH.n, k)
    assert c.phase_beta.shape == (GRAPH.num_directed_edges, k)
    if variation == "sinusoidal":
        np.testing.assert_array_equal(c.omega, [omega_max])
    else:  # band-limited, convex weights
        assert np.all((c.omega >= 0.2 * omega_max) & (c.omega <= omega_max))
        assert np.all(c.weight >= 0) and c.weight.sum() == pytest.approx(1.0)
    batch = batch_of(c, variation, amp)
    ts = np.linspace(0.0, 40.0, 801)
    alphas, betas = [], []
    for t in ts:
        a, b = batch.evaluate(np.array([t]))
        # the documented formula, evaluated here independently
        sa = np.sum(c.weight * np.sin(c.omega * t + c.phase_alpha), axis=1)
        sb = np.sum(c.weight * np.sin(c.omega * t + c.phase_beta), axis=1)
        np.testing.assert_allclose(a[0], c.alpha_bar * (1 + amp * sa), rtol=1e-13)
        np.testing.assert_allclose(b[0], c.beta_bar * (1 + amp * sb), rtol=1e-13)
        alphas.append(a[0])
        betas.append(b[0])
    al, be = np.array(alphas), np.array(betas)
    for v, bar in ((al, c.alpha_bar), (be, c.beta_bar)):
        assert np.all(np.abs(v) <= np.abs(bar) * (1 + amp) + 1e-12)
        # derivative bound |bar| A omega_max (finite differences, slack for the O(h^2) error)
        dv = np.abs(np.diff(v, axis=0)) / np.diff(ts)[:, None]
        assert np.all(dv <= np.abs(bar) * amp * omega_max * 1.001 + 1e-12)
        # it does vary, by a good part of its range
        assert np.all(np.ptp(v, axis=0) > 0.3 * amp * np.abs(bar))


def test_constant_evaluates_to_nominal_at_any_time() -> None:
    c = draw(np.random.default_rng(6))
    batch = batch_of(c, "constant", 0.5)
    assert not batch.time_varying
    for t in (0.0, 1.3, 1e4):
        a, b = batch.evaluate(np.array([t]))
        np.testing.assert_array_equal(a[0], c.alpha_bar)
        np.testing.assert_array_equal(b[0], c.beta_bar)


def test_zero_amplitude_batch_accepts_constant_samples() -> None:
    """Regression: ``variation='sinusoidal', amplitude=0`` is constant; its samples have no modes."""
    c = draw(np.random.default_rng(7), variation="constant")
    batch = batch_of(c, "sinusoidal", 0.0)
    a, _ = batch.evaluate(np.array([3.0]))
    np.testing.assert_array_equal(a[0], c.alpha_bar)


def test_batch_rows_evaluate_at_their_own_times() -> None:
    rng = np.random.default_rng(8)
    cs = [draw(rng, variation="smooth-random", frequency=3.0) for _ in range(3)]
    batch = CoefficientBatch(3, GRAPH, "smooth-random", 0.3)
    batch.assign(np.array([2, 0, 1]), cs)
    t = np.array([0.5, 7.0, 2.25])
    a, b = batch.evaluate(t)
    for row, k in ((2, 0), (0, 1), (1, 2)):
        one = batch_of(cs[k], "smooth-random", 0.3)
        a1, b1 = one.evaluate(t[row:row + 1])
        np.testing.assert_array_equal(a[row], a1[0])
        np.testing.assert_array_equal(b[row], b1[0])


def test_float32_keeps_phase_accuracy_at_large_times() -> None:
    """``omega t`` is formed in float64 even for float32 coefficients (rounding it to float32 first
    would cost an error of ~ ulp(t) * omega)."""
    c = draw(np.random.default_rng(9), variation="smooth-random", frequency=3.0)
    b64 = batch_of(c, "smooth-random", 0.5)
    b32 = batch_of(c, "smooth-random", 0.5, dtype=np.float32)
    for t in (12345.678, 54321.0625, 99999.9):
        a64, be64 = b64.evaluate(np.array([t]))
        a32, be32 = b32.evaluate(np.array([t]))
        assert a32.dtype == np.float32
        np.testing.assert_allclose(a32, a64, rtol=0, atol=2e-6 * np.abs(c.alpha_bar).max())
        np.testing.assert_allclose(be32, be64, rtol=0, atol=2e-6 * np.abs(c.beta_bar).max())


def test_assign_and_construct_validation() -> None:
    c = draw(np.random.default_rng(0), variation="constant")
    batch = CoefficientBatch(2, GRAPH, "sinusoidal", 0.3)
    with pytest.raises(InvalidParameterError, match="omega"):
        batch.assign(np.array([0]), [c])  # a constant sample in a time-varying batch
    with pytest.raises(InvalidParameterError, match="one per row"):
        batch.assign(np.array([0, 1]), [c])
    other = draw(np.random.default_rng(0), make_graph("ring", 5))
    with pytest.raises(InvalidParameterError, match="alpha_bar"):
        CoefficientBatch(1, GRAPH, "constant", 0.0).assign(np.array([0]), [other])
    with pytest.raises(InvalidParameterError, match=r"variation.*constant"):
        CoefficientBatch(1, GRAPH, "square-wave", 0.3)
    with pytest.raises(InvalidParameterError, match="amplitude"):
        CoefficientBatch(1, GRAPH, "sinusoidal", -0.1)
    with pytest.raises(InvalidParameterError, match="variation"):
        draw(np.random.default_rng(0), variation="bogus")


@pytest.mark.parametrize("variation", [np.array(["constant", "sinusoidal"]), ["sinusoidal"], None, 3])
def test_variation_must_be_a_name(variation: object) -> None:
    """An array, list or other non-string is a typed error (not numpy's ambiguous-truth ValueError)."""
    g = make_graph("ring", 4)
    bad: Any = variation
    with pytest.raises(InvalidParameterError, match="variation: must be one of"):
        sample_coefficients(np.random.default_rng(0), g, alpha=None, beta=None, alpha_range=(0.5, 1.5),
                            beta_range=(0.5, 1.5), antagonistic_fraction=0.0, variation=bad, frequency=1.0)
    with pytest.raises(InvalidParameterError, match="variation: must be one of"):
        CoefficientBatch(1, g, bad, 0.2)
