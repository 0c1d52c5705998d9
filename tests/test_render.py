"""Rendering: RGB frames of the graph coloured by x_i and the recent trajectories, headless
``human`` mode, lazy matplotlib import, and PettingZoo's render test."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from conftest import sb3_adapter as SharedPolicyVecEnv

import consensus_env as ce
from consensus_env.envs import consensus_v0, render
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv

with warnings.catch_warnings():  # pettingzoo.test imports PettingZoo's deprecated classic envs
    warnings.simplefilter("ignore", DeprecationWarning)
    from pettingzoo.test import render_test


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(render, "interactive_backend", lambda: False)


def test_rgb_array_frame_follows_the_state() -> None:
    env = ConsensusGymEnv("constant", n_agents=6, render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    assert isinstance(f0, np.ndarray) and f0.dtype == np.uint8 and f0.ndim == 3 and f0.shape[2] == 3
    assert f0.shape == (320, 640, 3) and f0.std() > 0  # not a blank canvas
    for _ in range(30):
        env.step(np.ones(6, np.float32))
    f1 = env.render()
    assert f1 is not None and f1.shape == f0.shape and not np.array_equal(f0, f1)
    # the node colours are the current x_i, and the trajectory panel holds the recent history
    renderer = env._engine._renderer
    x_now = env.core.x[0]
    np.testing.assert_allclose(renderer._nodes.get_array(), x_now)
    t, x, _ = env._engine.history.row(0)
    assert t[0] == 0.0 and t[-1] == pytest.approx(0.30) and np.array_equal(x[-1], x_now)
    np.testing.assert_allclose(renderer._x_lines[2].get_ydata(), x[:, 2])
    env.close()


def test_history_is_per_episode_and_bounded() -> None:
    env = ce.parallel_env("paper-a", render_mode="rgb_array", max_cycles=500)
    env.reset(seed=0)
    for _ in range(250):
        env.step({a: [0.0] for a in env.agents})
    t, _, _ = env._engine.history.row(0)
    assert len(t) == 200 and np.all(np.diff(t) > 0) and t[-1] == pytest.approx(2.5)
    env.reset()
    t, _, _ = env._engine.history.row(0)
    assert t.tolist() == [0.0]
    assert env.render().shape == (320, 640, 3)


def test_human_mode_returns_none_without_warnings() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = ce.parallel_env("paper-a", render_mode="human", max_cycles=3)
        env.reset(seed=0)
        env.step({a: [0.5] for a in env.agents})
        assert env.render() is None
        env.close()
    assert [str(w.message) for w in caught] == []


def test_pettingzoo_render_test() -> None:
    render_test(functools.partial(consensus_v0.env, "constant", n_agents=4, max_cycles=20))


def test_vector_and_sb3_frames() -> None:
    venv = ConsensusVectorEnv(2, scenario="paper-b", render_mode="rgb_array", max_cycles=4)
    venv.reset(seed=0)
    for _ in range(5):  # through an autoreset
        venv.step(np.zeros((2, 3), np.float32))
    frames = venv.render()
    assert frames is not None and len(frames) == 2 and all(f.shape == (320, 640, 3) for f in frames)
    sb3 = SharedPolicyVecEnv(num_envs=2, render_mode="rgb_array")
    sb3.reset()
    sb3.step(np.zeros((6, 1), np.float32))
    big = sb3.render(mode="rgb_array")
    assert big is not None and big.dtype == np.uint8 and big.ndim == 3


def test_render_without_mode_warns_and_returns_none() -> None:
    env = ConsensusGymEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render mode"):
        assert env.render() is None


def test_lazy_matplotlib_and_headless_human_in_a_fresh_interpreter() -> None:
    code = ("import sys, numpy as np, gymnasium as gym, consensus_env as ce\n"
            "env = gym.make('consensus_env/Consensus-v0', max_cycles=5)\n"
            "env.reset(seed=0); env.step(np.zeros(3, np.float32))\n"
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported without rendering'\n"
            "env = ce.parallel_env(render_mode='human', max_cycles=3)\n"
            "env.reset(seed=0)\n"
            "assert env.render() is None\n"
            "env.close()\n"
            "env = ce.envs.ConsensusGymEnv(render_mode='rgb_array')\n"
            "env.reset(seed=0)\n"
            "print(env.render().shape)\n")
    out = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True,
                         env={k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
                         | {"MPLBACKEND": "Agg"}, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(320, 640, 3)"
