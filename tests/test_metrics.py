"""Metrics against closed forms on hand-made arrays."""

from __future__ import annotations

import numpy as np
import pytest

from consensus_env import metrics


def test_final_error() -> None:
    # mean(x0) = 1, |x(T) - 1| = (0, 1, 2)
    assert metrics.final_error(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 3.0])) == 2.0
    # batched: (2, n)
    out = metrics.final_error(np.array([[1.0, 2.0], [5.0, 5.0]]), np.array([[0.0, 2.0], [4.0, 8.0]]))
    np.testing.assert_array_equal(out, [1.0, 1.0])
    # the paper's case (a) settles at 0.6 = mean(0.2, 0.4, 1.2)
    assert metrics.final_error(np.full(3, 0.6), np.array([0.2, 0.4, 1.2])) == pytest.approx(0.0, abs=1e-15)


def test_disagreement_and_tracking_error() -> None:
    assert metrics.disagreement(np.array([1.0, 2.0, 3.0])) == pytest.approx(np.sqrt(2.0))
    assert metrics.disagreement(np.full(4, 7.5)) == 0.0
    x = np.array([[[3.0, 0.0], [1.0, 1.0]]])  # (K+1=1, B=2, n=2)
    np.testing.assert_allclose(metrics.disagreement(x), [[np.sqrt(4.5), 0.0]])
    assert metrics.tracking_error(np.array([3.0, 4.0]), np.zeros(2)) == 5.0
    ones = np.ones((3, 2, 4))
    np.testing.assert_allclose(metrics.tracking_error(ones, 0 * ones), np.full((3, 2), 2.0))


def test_tracking_ise_against_analytic_integral() -> None:
    t = np.linspace(0.0, 3.0, 3001)
    h = t[1] - t[0]
    e = np.exp(-t)  # two agents with error e^{-t} and 2 e^{-t}: ||x - r||^2 = 5 e^{-2t}
    x = np.stack([e, 2 * e], axis=1) + 1.0
    r = np.ones_like(x)
    exact = 5.0 * (1.0 - np.exp(-6.0)) / 2.0
    ise = metrics.tracking_ise(x, r, t)
    # trapezoid error: (T h^2 / 12) max |f''| = 3 h^2 / 12 * 20
    assert abs(ise - exact) <= 5.0 * h**2 + 1e-15
    assert abs(ise - exact) > 0  # really the trapezoid rule, not something exact
    # a linear integrand is integrated exactly: ||x - r||^2 = t on a coarse, uneven grid
    tc = np.array([0.0, 0.3, 1.0, 2.5])
    xc = np.sqrt(tc)[:, None]
    assert metrics.tracking_ise(xc, np.zeros_like(xc), tc) == pytest.approx(2.5**2 / 2)
    # batched (K+1, B, n)
    xb = np.stack([x, 2 * x - 1.0], axis=1)
    rb = np.ones_like(xb)
    np.testing.assert_allclose(metrics.tracking_ise(xb, rb, t), [ise, 4 * ise])


def test_control_effort_is_exact_for_held_input() -> None:
    # u = (1, -2) held for K = 5 steps of dt = 0.1: int ||u||^2 dt = 5 * 0.1 * 5
    u = np.tile([1.0, -2.0], (5, 1))
    assert metrics.control_effort(u, 0.1) == pytest.approx(2.5)
    # piecewise: steps with |u|^2 = k^2 for k = 0..3, dt = 0.5 -> 0.5 * (0 + 1 + 4 + 9)
    u2 = np.arange(4.0)[:, None]
    assert metrics.control_effort(u2, 0.5) == pytest.approx(7.0)
    ub = np.stack([u, 3 * u], axis=1)  # (K, B, n)
    np.testing.assert_allclose(metrics.control_effort(ub, 0.1), [2.5, 22.5])
    assert metrics.control_effort(np.zeros((0, 3)), 0.1) == 0.0


def test_time_to_consensus() -> None:
    t = np.arange(6) * 0.5  # 0, 0.5, ..., 2.5
    x0 = np.array([0.0, 2.0])  # mean 1
    # deviation from 1: 1, 0.5, 0.2, 0.005, 0.001, 0.0 -> inside eps=0.01 from t=1.5 on
    dev = np.array([1.0, 0.5, 0.2, 0.005, 0.001, 0.0])
    x = np.stack([1 - dev, 1 + dev], axis=1)
    assert metrics.time_to_consensus(x, t, x0, eps=0.01) == 1.5
    assert metrics.time_to_consensus(x, t, x0, eps=0.3) == 1.0
    assert metrics.time_to_consensus(x, t, x0, eps=2.0) == 0.0  # inside from the start
    # enters the band, leaves again, settles later: the LAST entry counts
    dev2 = np.array([1.0, 0.001, 0.5, 0.001, 0.001, 0.001])
    x2 = np.stack([1 - dev2, 1 + dev2], axis=1)
    assert metrics.time_to_consensus(x2, t, x0, eps=0.01) == 1.5
    # never settles -> inf; outside only at the very end -> inf
    dev3 = np.array([1.0, 0.001, 0.001, 0.001, 0.001, 0.2])
    x3 = np.stack([1 - dev3, 1 + dev3], axis=1)
    assert metrics.time_to_consensus(x3, t, x0, eps=0.01) == np.inf
    assert metrics.time_to_consensus(np.full((6, 2), 5.0), t, x0) == np.inf
    # batched (K+1, B, n)
    xb = np.stack([x, x2, x3], axis=1)
    out = metrics.time_to_consensus(xb, t, np.tile(x0, (3, 1)), eps=0.01)
    np.testing.assert_array_equal(out, [1.5, 1.5, np.inf])
    # consensus at the wrong value is not consensus to the average
    assert metrics.time_to_consensus(np.full((6, 2), 1.5), t, x0, eps=0.01) == np.inf
