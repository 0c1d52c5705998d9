"""What is bit-reproducible: re-training a learner of the table with the same task, seed, budget,
torch thread count, machine and library versions gives the same saved policy, array for array, and
so the same scores (the benchmark's runs record the versions beside every policy)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from consensus_env.benchmark import get_task
from consensus_env.policies import load_policy
from training import learners
from training.learners import Run, get_learner

TASK = get_task("Paper3-v1")


@pytest.mark.parametrize("algo", ["ppo", "native-ppo", "native-gru", "native-residual"])
def test_retraining_with_the_same_seed_gives_the_same_policy(algo: str, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    shipped = learners.native_config
    small = {"agent_rows": 12, "rollout_steps": 16, "minibatch": 96, "epochs": 2, "seq_len": 8}
    monkeypatch.setattr(learners, "native_config", lambda name, track: {**shipped(name, track), **small})
    weights = []
    for k in range(2):
        get_learner(algo).train(Run(task=TASK, seed=3, out=tmp_path / str(k), budget=1200))
        saved = load_policy(tmp_path / str(k) / "policy")
        weights.append(saved.weights)
        assert saved.spec.versions["numpy"] == np.__version__ and "torch" in saved.spec.versions
    assert weights[0].keys() == weights[1].keys()
    for name in weights[0]:
        np.testing.assert_array_equal(weights[0][name], weights[1][name], err_msg=name)
    other = tmp_path / "other"
    get_learner(algo).train(Run(task=TASK, seed=4, out=other, budget=1200))
    assert any(not np.array_equal(weights[0][k], v) for k, v in load_policy(other / "policy").weights.items())
