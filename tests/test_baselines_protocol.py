"""One protocol for classical and learned policies: SB3's evaluate_policy runs our controllers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from baselines import AdaptiveController, BaseController, OracleController, Policy, ZeroController

pytest.importorskip("stable_baselines3")


def test_sb3_evaluate_policy_runs_controllers_on_the_shared_policy_vec_env() -> None:
    """SB3's evaluate_policy drives predict(obs (B*n, S), state, episode_start) over auto-resetting
    episodes; the per-agent reward -(x_i - r_i)^2 - c a_i^2 ranks zero < adaptive < oracle."""
    from stable_baselines3.common.evaluation import evaluate_policy

    from consensus_env.wrappers import SharedPolicyVecEnv

    venv = SharedPolicyVecEnv(2, "paper-b", max_cycles=500)
    means = {}
    for name in ("zero", "adaptive", "oracle"):
        ctl: BaseController
        if name == "adaptive":
            ctl = AdaptiveController.paper_settings(venv)
        elif name == "oracle":
            ctl = OracleController(venv)
        else:
            ctl = ZeroController(venv)
        assert isinstance(ctl, Policy)
        venv.seed(0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # no Monitor wrapper: SB3 warns
            rewards, lengths = evaluate_policy(ctl, venv, n_eval_episodes=6, deterministic=True,
                                               return_episode_rewards=True)
        assert lengths == [500] * 6
        means[name] = float(np.mean(rewards))
    assert means["zero"] < means["adaptive"] < means["oracle"] < 0
    assert means["adaptive"] > 0.01 * means["zero"]  # over 100 times less tracking cost
