"""Zero input (Figure 1), fixed-gain tracking and the plain consensus protocol against expm."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import consensus_env as ce
from baselines import (
    ConsensusProtocolController,
    FixedGainController,
    ZeroController,
    agent_names,
    make_context,
)
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation

X0 = np.array([0.2, 0.4, 1.2])
CASES = {  # typed from the paper's Figure 1 caption
    "a": ((1.0, 2.0, 1.0), (1.0, 1.0, 1.0, 1.0)),
    "b": ((1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)),
    "c": ((1.0, 2.0, 1.0), (-1.0, -1.0, 1.0, 1.0)),
    "d": ((1.0, 1.5, 1.0), (1.0, 1.0, 1.0, 1.0)),
}
L_LINE = np.array([[1.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]])


def plant(case: str) -> np.ndarray:
    (a1, a2, a3), (b12, b21, b23, b32) = CASES[case]
    return np.array([[-a1, b12, 0.0], [b21, -a2, b23], [0.0, b32, -a3]])


@pytest.mark.parametrize("case", "abcd")
def test_zero_input_reproduces_figure1(case: str) -> None:
    sc = ce.make_scenario(f"paper-{case}")
    tr = ce.simulate(sc, ZeroController(make_context(sc)), horizon=20.0, dt=0.01)
    exact = scipy.linalg.expm(plant(case) * 20.0) @ X0
    np.testing.assert_allclose(tr.x[-1], exact, rtol=1e-9, atol=1e-12)
    assert np.all(tr.u == 0.0)
    averages = bool(np.abs(exact - 0.6).max() < 1e-3)
    assert averages == (case == "a")  # Remark 1: only case (a) reaches average consensus
    assert (np.abs(tr.x[-1] - 0.6).max() < 1e-3) == (case == "a")


@pytest.mark.parametrize("case", "bcd")
def test_fixed_gain_matches_block_expm(case: str) -> None:
    """u = -k (x - r): d/dt [x; r] = [[A - K, K], [0, -L]] [x; r]."""
    k = np.array([2.0, 1.0, 0.5])
    sc = ce.make_scenario(f"paper-{case}")
    tr = ce.simulate(sc, FixedGainController(make_context(sc, dt=0.001), k=k), horizon=5.0, dt=0.001)
    m = np.block([[plant(case) - np.diag(k), np.diag(k)], [np.zeros((3, 3)), -L_LINE]])
    exact = scipy.linalg.expm(m * 5.0) @ np.concatenate([X0, X0])
    np.testing.assert_allclose(tr.x[-1], exact[:3], atol=2e-3)  # ZOH of u: O(dt) error
    np.testing.assert_allclose(tr.r[-1], exact[3:], atol=1e-12)


def test_consensus_protocol_matches_expm_and_fails_under_uncertainty() -> None:
    sc = ce.make_scenario("paper-d")
    tr = ce.simulate(sc, ConsensusProtocolController(make_context(sc, dt=0.001)), horizon=5.0, dt=0.001)
    exact = scipy.linalg.expm((plant("d") - L_LINE) * 5.0) @ X0
    np.testing.assert_allclose(tr.x[-1], exact, atol=2e-3)
    # on the nominal plant (alpha = beta = 0) it is the classical protocol: average consensus
    nominal = ce.make_scenario("paper-d", alpha=(0.0, 0.0, 0.0), beta=(0.0, 0.0, 0.0, 0.0))
    tr0 = ce.simulate(nominal, ConsensusProtocolController(make_context(nominal)), horizon=20.0, dt=0.01)
    np.testing.assert_allclose(tr0.x[-1], 0.6, atol=1e-4)
    assert np.abs(tr.x[-1] - 0.6).max() > 0.1


def test_act_on_pettingzoo_dicts_and_predict_shapes() -> None:
    sc = ce.make_scenario("constant", n_agents=5)
    layout = LocalObservation(sc.graph, prev_action=True, time_feature=True)
    ctx = make_context(sc, observation_builder=layout)
    ctl = FixedGainController(ctx, k=4.0)
    x = np.array([[0.1, 0.5, 0.9, 3.0, -4.0]])
    r = np.array([[0.2, 0.2, 0.2, 0.2, 0.2]])
    obs = ctx.observation_builder.build(x, r, t=np.zeros(1))[0]
    acts = ctl.act({a: obs[i] for i, a in enumerate(agent_names(5))})
    assert set(acts) == set(agent_names(5))
    for i, a in enumerate(agent_names(5)):
        assert acts[a].shape == (1,) and acts[a].dtype == np.float32
        expect = np.clip(-4.0 * (x[0, i] - 0.2) / sc.u_max, -1, 1)  # saturates for agents 3 and 4
        assert acts[a][0] == pytest.approx(expect, rel=1e-6)
    assert acts["agent_3"][0] == -1.0 and acts["agent_4"][0] == 1.0
    assert ctl.act({}) == {}
    with pytest.raises(InvalidParameterError, match="observations"):
        ctl.act({"agent_0": obs[0]})
    a, state = ctl.predict(np.concatenate([obs, obs]))
    assert a.shape == (10, 1) and state is None
    with pytest.raises(InvalidParameterError, match="observation"):
        ctl.predict(obs[:4])
    with pytest.raises(InvalidParameterError, match="observation"):
        ctl.predict(np.full_like(obs, np.nan))


def test_simple_controller_validation() -> None:
    ctx = make_context("paper-a")
    with pytest.raises(InvalidParameterError, match=r"^k:"):
        FixedGainController(ctx, k=(0.0, 0.0, 0.0))
    with pytest.raises(InvalidParameterError, match=r"^k:"):
        FixedGainController(ctx, k=-1.0)
    with pytest.raises(InvalidParameterError, match=r"^gain:"):
        ConsensusProtocolController(ctx, gain=0.0)
