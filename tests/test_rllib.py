"""RLlib: the MultiAgentEnv adapter keeps the PettingZoo env's agent order and episode ends, and
``consensus-train --framework rllib`` runs one training iteration on local Ray, checkpoints,
resumes, reports and writes the saved policy that ``consensus-eval --policy rllib:`` loads (and
``consensus-export rllib OUT`` writes the same one from the run's RLlib module).

Needs ``ray[rllib]`` (the ``distributed`` extra, in its own virtual environment: Ray pins
Gymnasium 1.2.2); skipped without it. Takes ~30-40 s on 2 cores, most of it starting Ray.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("ray.rllib")

import consensus_env  # noqa: E402
from baselines import make_context  # noqa: E402
from consensus_env.policies import load_bound, load_policy  # noqa: E402
from consensus_env.scenarios import make_scenario  # noqa: E402
from consensus_env.wrappers.rllib import ConsensusMultiAgentEnv  # noqa: E402
from training import export  # noqa: E402
from training.checkpoint import POLICY_DIR  # noqa: E402
from training.rllib_train import latest_rllib_checkpoint  # noqa: E402
from training.train import main  # noqa: E402

CONFIG: dict[str, Any] = {"scenario": "constant", "n_agents": 12, "dt": 0.05, "max_cycles": 5}


def test_adapter_keeps_agent_order_and_matches_the_parallel_env() -> None:
    env = ConsensusMultiAgentEnv(dict(CONFIG))
    ref = consensus_env.parallel_env(**CONFIG)
    names = [f"agent_{i}" for i in range(12)]  # agent_10 sorts before agent_2 as a string
    assert env.possible_agents == names
    assert list(env.observation_spaces) == names and list(env.action_spaces) == names
    assert env.get_observation_space("agent_3") is ref.observation_space("agent_3") or (
        env.get_observation_space("agent_3") == ref.observation_space("agent_3"))
    obs, _ = env.reset(seed=4)
    robs, _ = ref.reset(seed=4)
    assert list(obs) == names and env.agents == names
    rng = np.random.default_rng(0)
    for step in range(5):
        actions = {a: rng.uniform(-1, 1, 1).astype(np.float32) for a in names}
        obs, rew, term, trunc, _ = env.step(actions)
        robs, rrew, rterm, rtrunc, _ = ref.step(actions)
        for a in names:
            np.testing.assert_array_equal(obs[a], robs[a])
            assert rew[a] == pytest.approx(float(rrew[a]))
            assert (term[a], trunc[a]) == (rterm[a], rtrunc[a])
        last = step == 4
        assert trunc["__all__"] is last and term["__all__"] is False
    assert env.agents == []
    # the env contract is forwarded, so controllers can be built from the adapter
    assert env.scenario.n_agents == 12 and env.max_cycles == 5 and env.dt == 0.05


def test_rllib_one_iteration_checkpoint_resume_report(tmp_path: Path) -> None:
    out = tmp_path / "rl"
    base = ["--framework", "rllib", "--scenario", "paper-a", "--set", "alpha=None", "--set", "beta=None",
            "--set", "x0=None", "--dt", "0.05", "--max-cycles", "40", "--num-envs", "2", "--n-steps", "32",
            "--n-epochs", "1", "--net-arch", "16", "--no-progress-bar", "--out", str(out),
            "--report-seeds", "2"]
    per_iteration = 32 * 2 * 3  # agent-steps: n_steps env-steps per env copy, 3 agents
    try:
        assert main([*base, "--timesteps", "1", "--no-report"]) == 0  # exactly one iteration
        first = latest_rllib_checkpoint(out)
        assert first is not None and first.name == f"ckpt_{per_iteration:012d}"
        assert main(["--resume", str(out), "--timesteps", str(2 * per_iteration), "--report"]) == 0
    finally:
        ray.shutdown()
    summary = json.loads((out / "train.json").read_text())
    assert summary["resumed_from"] == first.name
    assert summary["agent_steps"] == 2 * per_iteration and summary["iterations"] == 1
    report = json.loads((out / "report.json").read_text())
    spec = f"rllib:{out / POLICY_DIR}"
    assert report["policy"] == spec
    assert {e["policy"] for e in report["splits"][0]["summary"]} == {spec, "adaptive", "oracle", "zero"}
    # the saved shared module acts like any controller
    ctx = make_context(make_scenario("paper-b"), dt=0.05, max_cycles=40)
    policy = load_bound(f"rllib:{out}", ctx)
    a, _ = policy.predict(np.zeros((6, ctx.observation_builder.size)))
    assert a.shape == (6, 1) and np.all(np.abs(a) <= 1)
    # consensus-export rllib OUT writes the same weights from the RLlib module
    again = load_policy(export.export("rllib", out, tmp_path / "again"))
    saved = load_policy(out / POLICY_DIR)
    assert set(again.weights) == set(saved.weights)
    for k, v in saved.weights.items():
        np.testing.assert_array_equal(again.weights[k], v)
    with pytest.raises(consensus_env.InvalidParameterError, match="no saved policy"):
        load_bound(f"rllib:{tmp_path}", ctx)
