"""The documented Gymnasium id builds the env in any process: the parent, ``spawn`` workers of
``AsyncVectorEnv`` and SB3's ``SubprocVecEnv`` with its default start method.

The worker checks run in a fresh interpreter started with ``python -c``: its spawn children
do not re-import a ``__main__`` module, so they have not imported ``consensus_env`` (a test
module would be re-imported by them and hide the problem)."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import pytest

import consensus_env
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv
from consensus_env.registration import ENV_ID, GYM_ID


def run_fresh(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_both_ids_name_the_same_env() -> None:
    assert consensus_env.GYM_ID == GYM_ID == f"consensus_env:{ENV_ID}"
    env = gym.make(GYM_ID, scenario="constant", n_agents=4)
    assert env.spec is not None and env.spec.id == ENV_ID
    assert isinstance(env.unwrapped, ConsensusGymEnv)
    assert isinstance(gym.make_vec(GYM_ID, num_envs=2).unwrapped, ConsensusVectorEnv)


def test_gym_id_works_in_a_fresh_interpreter_without_import() -> None:
    out = run_fresh(f"import gymnasium as gym; env = gym.make({GYM_ID!r}); print(env.reset(seed=0)[0].shape)")
    assert out.strip() == "(27,)"


def test_async_vector_env_with_spawn_workers() -> None:
    out = run_fresh(f"""
import gymnasium as gym
import numpy as np
envs = gym.vector.AsyncVectorEnv([lambda: gym.make({GYM_ID!r}, max_cycles=5)] * 2, context="spawn")
obs, _ = envs.reset(seed=3)
single = gym.make({GYM_ID!r}, max_cycles=5)
assert np.array_equal(obs[1], single.reset(seed=4)[0])
obs, *_ = envs.step(np.zeros((2, 3), np.float32))
envs.close()
print(obs.shape)
""")
    assert out.strip() == "(2, 27)"


def test_sb3_subproc_vec_env_default_start_method() -> None:
    pytest.importorskip("stable_baselines3")
    out = run_fresh(f"""
import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv
venv = make_vec_env({GYM_ID!r}, n_envs=2, vec_env_cls=SubprocVecEnv, env_kwargs={{"max_cycles": 5}})
obs = venv.reset()
for _ in range(6):  # across the time limit: SB3 resets the worker
    obs, rewards, dones, infos = venv.step(np.zeros((2, 3), np.float32))
venv.close()
print(obs.shape, bool(np.isfinite(rewards).all()))
""")
    assert out.strip() == "(2, 27) True"
