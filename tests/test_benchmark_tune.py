"""consensus-tune: the search, its declared budget, and the package data it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from consensus_env.benchmark import get_task, list_tasks, tuned_parameters
from training import tune


def test_tune_searches_the_declared_space_from_the_paper_settings() -> None:
    pytest.importorskip("optuna")
    task = get_task("Ring10-v1")
    seeds = task.seeds("validation", 3)
    result = tune.tune(task, "adaptive-tuned", trials=3, seeds=seeds)
    for name, (lo, hi) in tune.SPACE["adaptive-tuned"].items():
        assert lo <= result["params"][name] <= hi
    paper = tune.objective(task, "adaptive-tuned", tune.FIRST_TRIAL["adaptive-tuned"], seeds)
    assert result["validation_J"] <= paper  # the paper's settings are the first trial
    best = tune.objective(task, "adaptive-tuned", result["params"], seeds)
    assert result["validation_J"] == pytest.approx(best)
    assert result["tuning"]["validation_seeds"] == [seeds[0], seeds[-1] + 1]
    again = tune.tune(task, "adaptive-tuned", trials=3, seeds=seeds)
    assert again["params"] == result["params"]  # a fixed sampler seed


def test_cli_writes_a_table_in_the_package_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("optuna")
    out = tmp_path / "tuned.json"
    assert tune.main(["--task", "Paper3-v1", "--policy", "fixed-gain-tuned", "--trials", "2", "--seeds", "2",
                      "--output", str(out)]) == 0
    table = json.loads(out.read_text())
    assert set(table["Paper3-v1"]) == {"fixed-gain-tuned", "_tuning"}
    assert "Paper3-v1 fixed-gain-tuned: k=" in capsys.readouterr().out
    assert tune.main(["--task", "Nope-v1"]) == 2


def test_the_shipped_table_records_its_declared_budget() -> None:
    table = json.loads(tune.package_table_path().read_text())
    assert sorted(table) == sorted(list_tasks())
    for entry in table.values():
        for policy, trials in tune.TRIALS.items():
            record = entry["_tuning"][policy]
            assert record["trials"] == trials
            assert record["validation_seeds"] == [1_000_000, 1_000_032]
            assert record["sampler"] == "optuna TPESampler(seed=0)"


def test_v2_tasks_search_gains_inside_the_sampled_data_stable_range() -> None:
    for task_id in ("Ring10Sat-v2", "SmallWorldScale-v2"):
        task = get_task(task_id)
        for policy in tune.SPACE:
            hi = tune.search_space(task, policy)["k"][1]
            assert hi == pytest.approx(0.9 * 2 / task.dt) and hi < 2 / task.dt
            assert tuned_parameters(task_id, policy)["k"] <= hi  # the shipped values obey it
    assert tune.search_space(get_task("Ring10-v1"), "fixed-gain-tuned")["k"] == (0.1, 100.0)  # v1 as it was


def test_learner_tuning_starts_from_the_shipped_config_and_writes_its_record(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    """consensus-tune --algo: the first trial is the shipped config (its score is the first value
    recorded), the best config lies in the search space, the tuning record holds the declared budget."""
    pytest.importorskip("optuna")
    pytest.importorskip("torch")
    from training import learners

    shipped = learners.native_config
    small = {"agent_rows": 40, "rollout_steps": 32, "minibatch": 256, "epochs": 2}

    def config(name: str, track: str) -> dict[str, object]:
        return {**shipped(name, track), **small}

    monkeypatch.setattr(tune, "native_config", config)
    monkeypatch.setitem(tune.LEARNER_SPACE, "agent_rows", ("choice", [40, 80]))
    monkeypatch.setitem(tune.LEARNER_SPACE, "rollout_steps", ("choice", [32]))
    monkeypatch.setitem(tune.LEARNER_SPACE, "epochs", ("choice", [2]))
    out = tmp_path / "native-ppo.json"
    assert tune.main(["--algo", "native-ppo", "--track", "sample-efficiency", "--task", "Paper3-v1",
                      "--trials", "2", "--agent-steps", "1500", "--output", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2 trials x 1 tasks x 1,500 agent-steps" in text and "trial 0:" in text and "trial 1:" in text
    entry = json.loads(out.read_text())["tracks"]["sample-efficiency-v1"]
    record = entry["tuning"]
    assert record["trials"] == 2 and record["tasks"] == ["Paper3-v1"]
    assert record["agent_steps_per_task"] == 1500
    assert record["best_value"] == max(v for v in record["trial_values"] if v is not None)
    for name, dist in tune.LEARNER_SPACE.items():
        v = entry["config"][name]
        assert (dist[1] <= v <= dist[2]) if dist[0] in ("log", "float") else v in dist[1], name
    assert tune.main(["--algo", "sac"]) == 2  # not a native learner: one line


def test_the_shipped_learner_configs_record_their_tuning() -> None:
    from training.learners import NATIVE_LEARNERS, config_table

    for name in NATIVE_LEARNERS:
        tracks = config_table(name)["tracks"]
        assert set(tracks) == {"sample-efficiency-v1", "large-budget-v1"}
        for track, entry in tracks.items():
            assert entry["config"]["norm_value"] is True  # value normalisation on in every benchmark config
            record = entry["tuning"]
            if name == "native-ppo":  # tuned with the declared budget, its best config the shipped one
                declared = tune.LEARNER_TUNING[track]
                assert record["trials"] == declared["trials"] and record["tasks"] == declared["tasks"]
                assert record["agent_steps_per_task"] == declared["agent_steps"]
                assert record["best_value"] == max(v for v in record["trial_values"] if v is not None)
            else:  # native-ppo's config with the learner's own fields
                assert record["from"] == "native-ppo"
                ppo = config_table("native-ppo")["tracks"][track]["config"]
                assert all(entry["config"][k] == ppo[k] for k in tune.LEARNER_SPACE)
