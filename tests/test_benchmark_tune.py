"""consensus-tune: the search, its declared budget, and the package data it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from consensus_env.benchmark import get_task, list_tasks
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
