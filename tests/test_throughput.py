"""training.perf.throughput: the report's structure on a seconds-long run, the held-out score
against an independent rollout, and its command line (no time is asserted)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("benchmarl")
pytest.importorskip("stable_baselines3")

from consensus_env import parallel_env
from training.perf.throughput import (
    LEARNERS,
    RATIOS,
    SCORES,
    TEST_SEED,
    ThroughputConfig,
    format_report,
    held_out_return,
    main,
    measure,
    missing_libraries,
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


def test_quick_measurement_reports_every_learner() -> None:
    config = replace(ThroughputConfig.quick(), iterations=2)
    report = measure(config, repeats=2)
    results = report["results"]
    assert list(results) == list(LEARNERS)
    n = 10  # the default task's ring (Ring10TV-v1)
    per_iteration = config.num_envs * config.rollout_steps * n
    for name, r in results.items():
        assert r["rate"] > 0 and len(r["rates"]) == 2 and r["rate"] == pytest.approx(np.median(r["rates"]))
        if name == "bound":
            assert r["test_return"] is None
            assert r["agent_steps"] == r["iterations"] * config.minibatch // config.epochs
        else:
            iterations = 1 if name in ("sb3-ppo-64", "generic-mappo") else 2
            assert r["iterations"] == iterations and r["agent_steps"] == iterations * per_iteration
            assert np.isfinite(r["test_return"])
    assert set(report["ratios"]) == {key for key, _, _ in RATIOS} | {key for key, _ in SCORES}
    assert "score_native_sb3ppo_minus_sb3" in report["ratios"] and "native-sb3ppo/sb3" in report["ratios"]
    assert report["ratios"]["native/bound"] == pytest.approx(
        results["native-mappo"]["rate"] / results["bound"]["rate"])
    sb3 = results["sb3-ppo"]["test_return"]
    for key, name in SCORES:
        assert report["ratios"][key] == pytest.approx(results[name]["test_return"] - sb3)
    assert report["zero_return"] == pytest.approx(
        held_out_return(lambda o: np.zeros((o.shape[0], 1)), config))
    text = format_report(report)
    assert "bound (learner)" in text and "native/generic" in text and "zero input" in text


def test_command_line_writes_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.json"
    assert main(["--quick", "--learners", "bound", "sb3-ppo", "--json", str(out)]) == 0
    assert "sb3-ppo" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert list(data["results"]) == ["bound", "sb3-ppo"] and data["config"]["task"] == "Ring10TV-v1"


@pytest.mark.parametrize("argv, why", [(["--task", "nope"], "task"), (["--repeats", "0"], "--repeats"),
                                        (["--seed", "-1"], "--seed")])
def test_bad_input_is_one_line_and_status_2(argv: list[str], why: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--quick", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("python -m training.perf.throughput: error:") and why in err[0]
    with pytest.raises(SystemExit):
        main(["--learners", "sb3-a2c"])


def test_missing_libraries_name_the_learner_and_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "benchmarl" else real(name))
    missing = missing_libraries(LEARNERS)
    assert set(missing) == {"native-mappo", "native-ippo", "native-mappo-sb3ppo", "native-ippo-sb3ppo",
                            "generic-mappo"}
    assert missing["native-mappo"] == "benchmarl not installed (pip install consensus_env[benchmarl])"
