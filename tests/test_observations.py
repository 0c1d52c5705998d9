"""Local observations: the documented layout, filled in by hand on small graphs."""

from __future__ import annotations

import numpy as np
import pytest

from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.observations import LocalObservation


def test_layout_on_a_star_by_hand() -> None:
    # star on 4 nodes: hub 0 has neighbours 1, 2, 3; leaves have neighbour 0. D = 3.
    g = make_graph("star", 4)
    obs = LocalObservation(g, dtype=np.float64)
    assert obs.max_degree == 3 and obs.size == 12
    assert obs.slices == {"x": slice(0, 1), "r": slice(1, 2), "e": slice(2, 3), "x_nbr": slice(3, 6),
                          "r_nbr": slice(6, 9), "mask": slice(9, 12)}
    x = np.array([[1.0, 2.0, 3.0, 4.0]])
    r = np.array([[0.5, 0.25, 0.125, 0.0]])
    o = obs.build(x, r)
    assert o.shape == (1, 4, 12) and o.dtype == np.float64
    np.testing.assert_array_equal(o[0, 0], [1, 0.5, 0.5, 2, 3, 4, 0.25, 0.125, 0, 1, 1, 1])
    np.testing.assert_array_equal(o[0, 2], [3, 0.125, 2.875, 1, 0, 0, 0.5, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(o[0, 3], [4, 0, 4, 1, 0, 0, 0.5, 0, 0, 1, 0, 0])


def test_slots_follow_csr_order() -> None:
    g = make_graph("erdos-renyi", 10, seed=2, p=0.4)
    obs = LocalObservation(g, dtype=np.float64)
    rng = np.random.default_rng(0)
    x, r = rng.normal(size=(2, 10)), rng.normal(size=(2, 10))
    o = obs.build(x, r)
    d = obs.max_degree
    for i in range(10):
        nbrs = sorted(g.to_networkx().neighbors(i))
        for s in range(d):
            if s < len(nbrs):
                k = g.indptr[i] + s  # agent i's slot s is directed edge indptr[i] + s
                assert g.col[k] == nbrs[s]
                np.testing.assert_array_equal(o[:, i, 3 + s], x[:, nbrs[s]])
                np.testing.assert_array_equal(o[:, i, 3 + d + s], r[:, nbrs[s]])
                assert np.all(o[:, i, 3 + 2 * d + s] == 1)
            else:
                assert np.all(o[:, i, [3 + s, 3 + d + s, 3 + 2 * d + s]] == 0)


def test_optional_features_and_dtype() -> None:
    g = make_graph("line", 3)
    obs = LocalObservation(g, prev_action=True, time_feature=True)
    assert obs.size == 3 + 3 * 2 + 2 and obs.dtype == np.float32
    assert obs.slices["prev_u"] == slice(9, 10) and obs.slices["time"] == slice(10, 11)
    x = np.ones((2, 3))
    o = obs.build(x, x, t=np.array([1.0, 5.0]), horizon=10.0, prev_action=np.array([[0.1, -0.2, 1.0]] * 2))
    assert o.dtype == np.float32
    np.testing.assert_allclose(o[:, :, 9], [[0.1, -0.2, 1.0]] * 2, rtol=1e-7)
    np.testing.assert_allclose(o[:, :, 10], [[0.1] * 3, [0.5] * 3], rtol=1e-7)
    o0 = obs.build(x, x)  # defaults: zero previous action, time 0
    assert np.all(o0[:, :, 9:] == 0)


def test_custom_mask_hides_failed_links() -> None:
    g = make_graph("ring", 4)  # agent 0: neighbours 1, 3
    obs = LocalObservation(g, dtype=np.float64)
    mask = np.ones((1, 4, 2))
    mask[0, 0, 1] = 0.0  # agent 0 loses its link to 3
    x = np.arange(1.0, 5.0)[None]
    o = obs.build(x, 2 * x, mask=mask)
    np.testing.assert_array_equal(o[0, 0, 3:9], [2, 0, 4, 0, 1, 0])
    np.testing.assert_array_equal(o[0, 1, 3:9], [1, 3, 2, 6, 1, 1])


@pytest.mark.parametrize("n", [5, 17, 60])
def test_size_is_independent_of_n(n: int) -> None:
    assert LocalObservation(make_graph("ring", n)).size == 9
    assert LocalObservation(make_graph("grid", n * 4, rows=4)).size == 3 + 3 * 4


def test_shape_validation() -> None:
    obs = LocalObservation(make_graph("line", 3))
    with pytest.raises(InvalidParameterError, match="shape"):
        obs.build(np.zeros((1, 4)), np.zeros((1, 4)))
    with pytest.raises(InvalidParameterError, match="shape"):
        obs.build(np.zeros((1, 3)), np.zeros((2, 3)))
