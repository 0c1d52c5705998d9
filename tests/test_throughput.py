"""training.throughput: the report's structure on a seconds-long run, and the held-out score
against an independent rollout (no time is asserted)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("benchmarl")
pytest.importorskip("stable_baselines3")

from consensus_env import parallel_env
from training.throughput import (
    LEARNERS,
    TEST_SEED,
    ThroughputConfig,
    format_report,
    held_out_return,
    main,
    measure,
)


def test_held_out_return_is_the_mean_episode_return_of_single_envs() -> None:
    config = replace(ThroughputConfig.quick(), test_episodes=3)

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.clip(-0.5 * obs[:, 2:3], -1, 1)  # a fixed feedback on the tracking error

    returns = []
    for i in range(3):
        env = parallel_env(**config.env_kwargs())
        obs, _ = env.reset(seed=TEST_SEED + i)
        total = 0.0
        while env.agents:
            a = policy(np.stack([obs[ag] for ag in env.possible_agents]).astype(np.float64))
            obs, rewards, *_ = env.step({ag: a[k] for k, ag in enumerate(env.possible_agents)})
            total += float(np.mean(list(rewards.values())))
        returns.append(total)
    assert held_out_return(policy, config) == pytest.approx(np.mean(returns), rel=1e-9)


def test_quick_measurement_reports_every_learner(capsys: pytest.CaptureFixture[str]) -> None:
    config = ThroughputConfig.quick()
    report = measure(config, repeats=2)
    results = report["results"]
    assert list(results) == list(LEARNERS)
    n = 10  # the time-varying task's ring
    per_run = config.num_envs * config.rollout_steps * n
    for name, r in results.items():
        assert r["rate"] > 0 and len(r["rates"]) == 2 and r["rate"] == pytest.approx(np.median(r["rates"]))
        if name == "bound":
            assert r["test_return"] is None
        else:
            iterations = config.generic_iterations if name.startswith("generic") else config.iterations
            assert r["agent_steps"] == iterations * per_run
            assert np.isfinite(r["test_return"])
    assert set(report["ratios"]) == {"native/bound", "native-ippo/bound", "native/sb3", "native/sb3-64",
                                     "native-ippo/sb3", "native/generic", "score_native_minus_sb3"}
    assert report["ratios"]["native/bound"] == pytest.approx(
        results["native-mappo"]["rate"] / results["bound"]["rate"])
    text = format_report(report)
    assert "bound (learner)" in text and "native/generic" in text
    assert main(["--quick", "--learners", "bound", "sb3-ppo"]) == 0
    assert "sb3-ppo" in capsys.readouterr().out
