"""One seed rule for every view: ``None`` or an int ``>= 0``, a Python or a numpy integer.

Every view -- the PettingZoo parallel and AEC envs, the Gymnasium env (directly and through
``gym.make``), the vector env, the SB3 adapter, the TorchRL env, ``simulate`` and
``simulate_batch`` -- accepts the same seeds, and a numpy integer seeds exactly the episode its
Python int does; every view refuses the same values (bools, negatives, floats, strings, other
objects) with the same :class:`~consensus_env.errors.InvalidParameterError`, never another
library's exception (``gymnasium.error.Error``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import sb3_adapter as SharedPolicyVecEnv

import consensus_env as ce
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from consensus_env.registration import ENV_ID
from consensus_env.simulate import simulate, simulate_batch

SCENARIO = "constant"  # random coefficients and x0: a seed shows in the first observation
KW: dict[str, Any] = {"n_agents": 4, "max_cycles": 3}


def _torch_env() -> Any:
    pytest.importorskip("torchrl")
    from consensus_env.wrappers.torchrl import ConsensusTorchEnv

    return ConsensusTorchEnv(SCENARIO, num_envs=2, **KW)


def _torch_reset(seed: Any) -> Any:
    env = _torch_env()
    env.set_seed(seed)
    return env.reset()[("agents", "observation")].numpy()


def _aec_reset(seed: Any) -> Any:
    env = ce.env(SCENARIO, **KW)
    env.reset(seed=seed)
    return env.observe("agent_0")


def _sb3_reset(seed: Any) -> Any:
    venv = SharedPolicyVecEnv(2, SCENARIO, **KW)
    venv.seed(seed)
    return venv.reset()


def _engine_reset(seed: Any) -> Any:
    eng = BatchedConsensusEnv(SCENARIO, batch_size=2, **KW)
    eng.seed_rows(range(2), [seed, seed])
    eng.reset_rows(np.arange(2))
    return eng.observe()


#: view -> a reset with ``seed`` that returns what the seed determines (the first observations).
VIEWS: dict[str, Callable[[Any], Any]] = {
    "parallel": lambda s: np.stack(list(ce.parallel_env(SCENARIO, **KW).reset(seed=s)[0].values())),
    "aec": _aec_reset,
    "gym": lambda s: ConsensusGymEnv(SCENARIO, **KW).reset(seed=s)[0],
    "gym.make": lambda s: gym.make(ENV_ID, scenario=SCENARIO, **KW).reset(seed=s)[0],
    "vector": lambda s: ConsensusVectorEnv(2, SCENARIO, **KW).reset(seed=s)[0],
    "sb3": _sb3_reset,
    "torchrl": _torch_reset,
    "engine": _engine_reset,
    "simulate": lambda s: simulate(ce.make_scenario(SCENARIO, n_agents=4), horizon=0.01, dt=0.01, seed=s).x,
    "simulate_batch": lambda s: simulate_batch(ce.make_scenario(SCENARIO, n_agents=4), horizon=0.01, dt=0.01,
                                               seeds=[s, s]).x,
}

ACCEPTED = [0, 5, 2**70, np.int64(5), np.uint8(3), np.int32(7), np.uint64(2**63 + 1)]
REFUSED = [True, False, np.bool_(True), -1, np.int64(-1), np.int8(-3), 1.0, 5.5, np.float64(2.0), "5", b"5",
           object(), 1 + 0j, np.array(5), np.array([5])]


@pytest.mark.parametrize("view", list(VIEWS))
@pytest.mark.parametrize("seed", ACCEPTED, ids=repr)
def test_every_view_accepts_python_and_numpy_integers_alike(view: str, seed: Any) -> None:
    """A numpy integer seeds the same episode as the Python int of the same value."""
    got, want = VIEWS[view](seed), VIEWS[view](int(seed))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    other = VIEWS[view](int(seed) + 1)
    assert not np.array_equal(np.asarray(got), np.asarray(other))  # the seed is used


@pytest.mark.parametrize("view", list(VIEWS))
def test_none_draws_fresh_entropy(view: str) -> None:
    a, b = VIEWS[view](None), VIEWS[view](None)
    assert not np.array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("view", list(VIEWS))
@pytest.mark.parametrize("seed", REFUSED, ids=repr)
def test_every_view_refuses_the_same_seeds_with_the_same_error(view: str, seed: Any) -> None:
    with pytest.raises(ConsensusEnvError) as info:
        VIEWS[view](seed)
    assert type(info.value) is InvalidParameterError, type(info.value)
    msg = str(info.value)
    assert msg.startswith("seed: must be None or an int >= 0"), msg
    assert "\n" not in msg


def test_the_vector_env_takes_a_list_of_seeds_under_the_same_rule() -> None:
    """The vector env's own extra form, one seed per row: each entry follows the one rule."""
    env = ConsensusVectorEnv(2, SCENARIO, **KW)
    seeds: Any = [np.int64(3), 4]
    obs, _ = env.reset(seed=seeds)
    np.testing.assert_array_equal(obs, ConsensusVectorEnv(2, SCENARIO, **KW).reset(seed=3)[0])
    bads: list[Any] = [[True, 4], [-1, 4], [3.0, 4]]
    for bad in bads:
        with pytest.raises(InvalidParameterError, match=r"^seed: must be None or an int >= 0"):
            env.reset(seed=bad)
    one_and_a_half: Any = 1.5
    with pytest.raises(InvalidParameterError, match=r"^seed: must be None or an int >= 0 .*a list of 2"):
        env.reset(seed=one_and_a_half)
