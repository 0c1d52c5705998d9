"""The centralized Gymnasium env: registration, Gymnasium's and SB3's checkers (no warnings),
agreement with the PettingZoo env, episode ends and errors."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import consensus_env as ce
from consensus_env.envs import render
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.errors import EpisodeEndedError, InvalidActionError, UnknownParameterError
from consensus_env.registration import ENV_ID

KWARGS: list[dict[str, Any]] = [
    {},
    {"scenario": "constant", "graph": "ring", "n_agents": 5, "prev_action": True, "time_feature": True},
    {"scenario": "time-varying", "graph": "small-world", "n_agents": 8, "graph_params": {"p": 0.3},
     "reward": "shared", "graph_obs": True},
]


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    """``human`` rendering draws off-screen in these tests, whatever the machine's display."""
    monkeypatch.setattr(render, "interactive_backend", lambda: False)


def recorded(fn: Any, *args: Any, **kwargs: Any) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    return [str(w.message) for w in caught]


def test_registered_on_import() -> None:
    assert ENV_ID == "consensus_env/Consensus-v0" and ENV_ID in gym.registry
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "consensus_env.envs.gym_env:ConsensusGymEnv"
    assert spec.vector_entry_point == "consensus_env.envs.vector_env:ConsensusVectorEnv"
    ce.registration.register_envs()  # idempotent


def test_make_with_module_prefix_in_a_fresh_interpreter() -> None:
    code = ("import sys, gymnasium as gym\n"
            "assert 'consensus_env' not in sys.modules\n"
            "env = gym.make('consensus_env:consensus_env/Consensus-v0', scenario='paper-b', max_cycles=3)\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(obs.shape, env.unwrapped.scenario.name)\n")
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "Agg"}, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(27,) paper-b"


@pytest.mark.parametrize("kw", KWARGS)
def test_gymnasium_check_env_without_warnings(kw: dict[str, Any]) -> None:
    pytest.importorskip("matplotlib")  # the render check draws frames
    env = gym.make(ENV_ID, max_cycles=50, **kw)
    assert recorded(check_env, env.unwrapped) == []  # includes both render modes (env has a spec)
    raw = ConsensusGymEnv(max_cycles=50, **kw)
    assert recorded(check_env, raw, skip_render_check=True) == []


@pytest.mark.parametrize("kw", KWARGS)
def test_sb3_check_env_without_warnings(kw: dict[str, Any]) -> None:
    sb3_check_env = pytest.importorskip("stable_baselines3.common.env_checker").check_env
    assert recorded(sb3_check_env, ConsensusGymEnv(max_cycles=50, **kw)) == []


def test_make_then_play_without_warnings() -> None:
    def play() -> None:
        env = gym.make(ENV_ID, scenario="constant", n_agents=4, max_cycles=5)
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.close()

    assert recorded(play) == []


def test_spaces_and_contract() -> None:
    env = gym.make(ENV_ID, scenario="constant", n_agents=6, dt=0.02, max_cycles=40).unwrapped
    assert env.observation_space.shape == (6 * 9,) and env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (6,), np.float32)
    assert env.scenario.n_agents == 6 and env.dt == 0.02 and env.max_cycles == 40 and env.u_max == 10.0
    assert env.observation_builder.size == 9 and env.core.batch_size == 1
    assert env.obs_slices["mask"] == slice(7, 9)


@pytest.mark.parametrize("kw", KWARGS)
def test_agrees_with_the_parallel_env(kw: dict[str, Any]) -> None:
    """Same seed and actions: the gym obs is the stacked local obs, its reward their mean."""
    genv = ConsensusGymEnv(max_cycles=20, **kw)
    penv = ce.parallel_env(max_cycles=20, **kw)
    gobs, ginfo = genv.reset(seed=4)
    pobs, pinfo = penv.reset(seed=4)
    n = penv.max_num_agents
    rng = np.random.default_rng(1)
    for _ in range(20):
        np.testing.assert_array_equal(gobs.reshape(n, -1), np.stack([pobs[a] for a in penv.possible_agents]))
        assert ginfo == pinfo["agent_0"]
        a = rng.uniform(-1.5, 1.5, n).astype(np.float32)
        gobs, grew, gterm, gtrunc, ginfo = genv.step(a)
        pobs, prew, pterm, ptrunc, pinfo = penv.step({f"agent_{i}": a[i:i + 1] for i in range(n)})
        assert grew == pytest.approx(np.mean([prew[x] for x in penv.possible_agents]), rel=1e-12)
        assert gterm == pterm["agent_0"] and gtrunc == ptrunc["agent_0"]
    assert gtrunc and not gterm


def test_reward_and_truncation_then_episode_ended() -> None:
    env = ConsensusGymEnv("paper-a", max_cycles=3, obs_dtype=np.float64)
    obs, _ = env.reset(seed=0)
    for k in range(3):
        obs, rew, term, trunc, _ = env.step(np.full(3, 0.2, np.float32))
        x, r = obs.reshape(3, -1)[:, 0], obs.reshape(3, -1)[:, 1]
        assert rew == pytest.approx(np.mean(-((x - r) ** 2) - 0.01 * float(np.float32(0.2)) ** 2), rel=1e-10)
        assert trunc == (k == 2) and term is False and isinstance(rew, float)
    with pytest.raises(EpisodeEndedError):
        env.step(np.zeros(3, np.float32))
    env.reset()
    env.step(np.zeros(3, np.float32))


def test_divergence_terminates() -> None:
    env = ConsensusGymEnv("paper-d", divergence_bound=3.0)
    env.reset(seed=0)
    for _ in range(200):
        obs, rew, term, trunc, info = env.step(np.ones(3, np.float32))
        if term:
            break
    assert term and not trunc and info["diverged"] is True
    assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs) and np.isfinite(rew)


@pytest.mark.parametrize(("action", "match"), [
    (np.zeros(2), r"shape \(3,\)"), (np.zeros((1, 3)), r"shape \(3,\)"),
    (np.array([0.0, np.nan, 0.0]), "agent_1"), (np.array([0.0, 0.0, np.inf]), "agent_2"),
    ("go", "action"),
])
def test_bad_actions(action: Any, match: str) -> None:
    env = ConsensusGymEnv()
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match=match):
        env.step(action)


def test_unknown_keyword() -> None:
    with pytest.raises(UnknownParameterError, match="speed"):
        gym.make(ENV_ID, speed=3)


def test_seeding() -> None:
    env = ConsensusGymEnv("constant", n_agents=5)
    a, _ = env.reset(seed=8)
    b, _ = env.reset(seed=8)
    c, _ = env.reset(seed=9)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("make", [lambda: ConsensusGymEnv("paper-a"),
                                  lambda: __import__("consensus_env.envs.vector_env").envs.vector_env
                                  .ConsensusVectorEnv(2, "paper-a")])
def test_unknown_reset_options_are_rejected_naming_the_allowed_ones(make: Any) -> None:
    env = make()
    msg = r"reset\(options=...\) got unknown.*\['bogus'\]; allowed: \[\]"
    with pytest.raises(UnknownParameterError, match=msg):
        env.reset(options={"bogus": 1})
    env.reset(seed=0, options={})  # (Gymnasium's env checker passes an empty dict)
    env.reset(options=None)
