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


def _relaid(obs: np.ndarray, d: int, slots: int, tail: int) -> np.ndarray:
    """An independent re-lay of ``obs`` (``3 + 3 d + tail`` features) to ``slots`` neighbour slots."""
    out = np.zeros((*obs.shape[:-1], 3 + 3 * slots + tail), dtype=obs.dtype)
    out[..., :3] = obs[..., :3]
    for k in range(3):
        out[..., 3 + k * slots:3 + k * slots + d] = obs[..., 3 + k * d:3 + (k + 1) * d]
    if tail:
        out[..., -tail:] = obs[..., -tail:]
    return out


@pytest.mark.parametrize("task_id", ["Ring10-v1", "SmallWorld20Links-v1", "SmallWorld20Noisy-v1"])
def test_padded_slots_are_the_graphs_observation_relaid(task_id: str) -> None:
    """``max_degree=D'`` observations equal the graph's own ``D``-slot observations with the slots
    beyond ``D`` zero and masked, the optional features kept, on every step (the scale-free
    features, link failures and the noisy delayed channel included)."""
    from consensus_env.benchmark import get_task
    from consensus_env.envs.batched import BatchedConsensusEnv

    kw = get_task(task_id).make_env_kwargs("learner")
    envs = [BatchedConsensusEnv(batch_size=3, max_degree=slots, **kw) for slots in (None, 9)]
    for env in envs:
        env.seed_rows(range(3), [4, 5, 6])
        env.reset_rows(np.arange(3))
    d, tail = envs[0].observation_builder.max_degree, 2
    assert envs[1].agent_observation_space.shape == (3 + 3 * 9 + tail,)
    rng = np.random.default_rng(0)
    plain, padded = envs[0].observe(), envs[1].observe()
    for _ in range(12):
        np.testing.assert_array_equal(padded, _relaid(plain, d, 9, tail))
        a = rng.uniform(-1, 1, (3, envs[0].n))
        plain, padded = (env.step_observe(a)[0] for env in envs)


def test_padding_is_refused_below_the_graphs_degree() -> None:
    from consensus_env.envs.batched import BatchedConsensusEnv

    with pytest.raises(InvalidParameterError, match="max_degree"):
        BatchedConsensusEnv("constant", max_degree=1)
    with pytest.raises(InvalidParameterError, match="max_degree"):
        BatchedConsensusEnv("constant", max_degree=4, graph_obs=True)
    with pytest.raises(InvalidParameterError, match="max_degree"):
        LocalObservation(make_graph("ring", 5), slots=1)
