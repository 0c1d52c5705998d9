"""The native vector env: built through ``vector_entry_point``, row b == a single env seeded
s + b (bit for bit, across next-step autoresets), Gymnasium 1.x autoreset semantics."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from hypothesis import given, settings
from hypothesis import strategies as st

from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.errors import InvalidActionError, InvalidParameterError, UnknownParameterError
from consensus_env.registration import ENV_ID
from consensus_env.rewards import mean_over_agents

CASES: list[dict[str, Any]] = [
    {"scenario": "paper-a"},  # exact ZOH, deterministic instance
    {"scenario": "constant", "graph": "ring", "n_agents": 5, "prev_action": True},  # exact, random draws
    {"scenario": "time-varying", "graph": "small-world", "n_agents": 8, "graph_params": {"p": 0.3},
     "time_feature": True},  # RK4, time-varying
    {"scenario": "antagonistic", "n_agents": 40, "reward": "shared", "graph_obs": True},  # sparse RK4
    {"scenario": "constant", "n_agents": 6, "link_model": "markov", "link_mean_up": 0.03,
     "link_mean_down": 0.02, "obs_noise_std": 0.05, "own_noise_std": 0.02, "delay_steps": 2,
     "quantisation_step": 0.01},  # link failures and imperfect information: per-row draws
    {"scenario": "time-varying", "n_agents": 5, "link_model": "bernoulli", "link_drop_prob": 0.3},
]


def make_vec(num_envs: int, **kw: Any) -> Any:
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", **kw)


def test_make_vec_builds_the_native_vector_env() -> None:
    envs = make_vec(3, scenario="constant", n_agents=6, max_cycles=9)
    assert isinstance(envs.unwrapped, ConsensusVectorEnv)
    assert envs.num_envs == 3 and envs.unwrapped.core.batch_size == 3  # one core for all rows
    assert envs.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert envs.single_observation_space.shape == (6 * 9,)
    assert envs.observation_space.shape == (3, 6 * 9)
    assert envs.action_space.shape == (3, 6)
    v = envs.unwrapped
    assert v.max_cycles == 9 and v.scenario.n_agents == 6 and v.dt == 0.01 and v.u_max == 10.0
    assert v.observation_builder.size == 9 and v.obs_slices["x"] == slice(0, 1)
    # the default vectorization mode picks the vector entry point too
    assert isinstance(gym.make_vec(ENV_ID, num_envs=2).unwrapped, ConsensusVectorEnv)


@pytest.mark.parametrize("kw", CASES)
def test_rows_equal_single_envs_bit_for_bit(kw: dict[str, Any]) -> None:
    b, seed, max_cycles, steps = 4, 17, 6, 20
    envs = make_vec(b, max_cycles=max_cycles, **kw)
    singles = [ConsensusGymEnv(max_cycles=max_cycles, **kw) for _ in range(b)]
    obs, infos = envs.reset(seed=seed)
    single = [s.reset(seed=seed + i) for i, s in enumerate(singles)]
    for i in range(b):
        assert np.array_equal(obs[i], single[i][0])
    n = envs.unwrapped.scenario.n_agents
    rng = np.random.default_rng(0)
    done = [False] * b
    restarts = 0
    for _ in range(steps):
        act = rng.uniform(-1.3, 1.3, (b, n)).astype(np.float32)
        obs, rew, term, trunc, infos = envs.step(act)
        for i, s in enumerate(singles):
            if done[i]:  # next-step autoreset: the single env is reset without a seed
                o, info = s.reset()
                r, te, tr = 0.0, False, False
                restarts += 1
            else:
                o, r, te, tr, info = s.step(act[i])
            assert np.array_equal(obs[i], o), i
            assert rew[i] == r and term[i] == te and trunc[i] == tr
            for key, value in info.items():
                assert infos[key][i] == value and infos[f"_{key}"][i]
            done[i] = te or tr
    assert restarts >= b  # the comparison went through autoresets


@settings(max_examples=60)
@given(st.integers(1, 6), st.integers(1, 300), st.sampled_from(["float32", "float64"]), st.integers(-30, 30),
       st.integers(0, 2**32 - 1))
def test_property_team_reward_is_the_mean_bit_for_bit(batch: int, n: int, dtype: str, scale: int,
                                                      seed: int) -> None:
    """``mean_over_agents`` (a division in the dtype) against numpy's ``mean`` (a float64 division,
    rounded): the same values, the same dtype, on rows of any sign and magnitude."""
    rng = np.random.default_rng(seed)
    magnitude = 10.0 ** rng.uniform(-3, 3, (batch, n)) * 2.0**scale
    rewards = (rng.standard_normal((batch, n)) * magnitude).astype(dtype)
    got = mean_over_agents(rewards)
    want = rewards.mean(axis=1)
    assert got.dtype == want.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(got, want)
    for b in range(batch):  # the single env's float(rewards[0].mean())
        assert float(got[b]) == float(rewards[b].mean())


def test_info_masks_are_separate_arrays() -> None:
    envs = ConsensusVectorEnv(3, "paper-a")
    for infos in (envs.reset(seed=0)[1], envs.step(np.zeros((3, 3), np.float32))[4]):
        masks = [v for k, v in infos.items() if k.startswith("_")]
        assert len(masks) == 6 and all(m.dtype == bool and m.shape == (3,) and m.all() for m in masks)
        masks[0][0] = False  # a consumer writing one mask changes no other
        assert all(m.all() for m in masks[1:])
    envs.close()


def test_next_step_autoreset_semantics() -> None:
    envs = make_vec(2, scenario="constant", n_agents=4, max_cycles=3)
    obs0, _ = envs.reset(seed=0)
    zeros = np.zeros((2, 4), np.float32)
    for _ in range(2):
        _, _, term, trunc, _ = envs.step(zeros)
        assert not trunc.any()
    final, rew, term, trunc, infos = envs.step(zeros)
    assert trunc.all() and not term.any() and np.all(infos["t"] == pytest.approx(0.03))
    # the next step ignores its actions (NaN is fine there), restarts and reports reward 0
    obs, rew, term, trunc, infos = envs.step(np.full((2, 4), np.nan, np.float32))
    assert np.all(rew == 0.0) and not term.any() and not trunc.any()
    assert np.all(infos["t"] == 0.0)
    assert not np.array_equal(obs, final) and not np.array_equal(obs, obs0)  # fresh random episodes
    o, *_ = envs.step(zeros)
    assert np.all(np.isfinite(o))


def test_divergence_in_one_row_only() -> None:
    envs = make_vec(3, scenario="paper-d", divergence_bound=3.0, max_cycles=500)
    envs.reset(seed=0)
    act = np.zeros((3, 3), np.float32)
    act[1] = 1.0
    for _ in range(200):
        obs, rew, term, _, infos = envs.step(act)
        if term.any():
            break
    assert term.tolist() == [False, True, False] and infos["diverged"].tolist() == [False, True, False]
    assert np.all(np.isfinite(obs)) and envs.observation_space.contains(obs) and np.all(np.isfinite(rew))
    obs, rew, term, _, infos = envs.step(act)
    assert not term.any() and infos["t"][1] == 0.0 and infos["t"][0] > 0.0


def test_seed_list_and_bad_inputs() -> None:
    envs = make_vec(2, scenario="constant", n_agents=5)
    a, _ = envs.reset(seed=[3, 9])
    b0, _ = ConsensusGymEnv("constant", n_agents=5).reset(seed=3)
    b1, _ = ConsensusGymEnv("constant", n_agents=5).reset(seed=9)
    assert np.array_equal(a[0], b0) and np.array_equal(a[1], b1)
    with pytest.raises(InvalidParameterError, match="seed"):
        envs.reset(seed=[1, 2, 3])
    with pytest.raises(InvalidParameterError, match="seed"):
        envs.reset(seed=-4)
    with pytest.raises(InvalidActionError, match=r"\(2, 5\)"):
        envs.step(np.zeros((2, 4)))
    with pytest.raises(InvalidActionError, match="environment 1, agent_3"):
        bad = np.zeros((2, 5))
        bad[1, 3] = np.nan
        envs.step(bad)
    with pytest.raises(InvalidParameterError, match="num_envs"):
        ConsensusVectorEnv(0)
    with pytest.raises(UnknownParameterError, match="speed"):
        make_vec(2, speed=1)


def test_close_is_idempotent() -> None:
    envs = make_vec(2)
    envs.close()
    envs.close()
    assert envs.unwrapped.closed


@pytest.mark.parametrize("kw", CASES[:3])
def test_same_as_gymnasium_sync_vector_env(kw: dict[str, Any]) -> None:
    """Gymnasium's own SyncVectorEnv over single envs (its reference next-step autoreset) gives
    exactly what the native vector env gives."""
    native = make_vec(3, max_cycles=5, **kw)
    sync = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="sync", max_cycles=5, **kw)
    assert sync.metadata["autoreset_mode"] is native.metadata["autoreset_mode"]
    a, ia = native.reset(seed=21)
    b, ib = sync.reset(seed=21)
    rng = np.random.default_rng(4)
    for _ in range(16):
        assert np.array_equal(a, b)
        assert ia.keys() == ib.keys() and all(np.array_equal(ia[k], ib[k]) for k in ia)
        act = rng.uniform(-1, 1, native.action_space.shape).astype(np.float32)
        a, ra, ta, tra, ia = native.step(act)
        b, rb, tb, trb, ib = sync.step(act)
        assert np.array_equal(ra, rb) and np.array_equal(ta, tb) and np.array_equal(tra, trb)
