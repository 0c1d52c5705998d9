"""The benchmark end to end on one task with a tiny budget and two training seeds: run (and
resume), report, and consensus-eval / consensus-train --task on its output (about 30 s)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("matplotlib")

from consensus_env.benchmark import get_task, list_tasks
from training import benchmark, train
from training.benchmark_report import KEEP_MARKER
from training.evaluation import evaluate

TASK = "Paper3-v1"


def test_benchmark_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = tmp_path / "results"
    common = ["--results", str(results), "--tasks", TASK, "--test-seeds", "3", "--no-progress"]
    assert benchmark.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert all(t in listing for t in list_tasks())
    assert benchmark.main(["run", "--algos", "ppo", "--seeds", "0-1", "--budget", "500", *common]) == 0
    out = capsys.readouterr().out
    assert "2 runs to do, 0 already done" in out
    for seed in (0, 1):
        scores = json.loads((results / "runs" / TASK / "ppo" / f"seed{seed}" / "scores.json").read_text())
        assert scores["task"] == TASK and scores["definition_hash"] == get_task(TASK).definition_hash()
        assert len(scores["episodes"]["primary"]) == 3 and set(scores["symmetry_J"]) >= {"negated", "shifted"}
    assert benchmark.main(["run", "--algos", "ppo", "--seeds", "0-1", "--budget", "500", *common]) == 0
    assert "0 runs to do, 2 already done" in capsys.readouterr().out  # resumed: nothing left

    docs = tmp_path / "docs" / "results.md"
    docs.parent.mkdir()
    docs.write_text(f"old\n{KEEP_MARKER}\n## Kept section\n", encoding="utf-8")
    figure = tmp_path / "docs" / "figures" / "profile.png"
    assert benchmark.main(["report", "--results", str(results), "--docs", str(docs), "--figure", str(figure),
                           "--reps", "200"]) == 0
    res = json.loads((results / "v1.json").read_text())
    assert res["schema"] == "consensus_env-benchmark-results/1"
    assert [r["seed"] for r in res["runs"]] == [0, 1] and all(not r["full_budget"] for r in res["runs"])
    ppo = res["aggregate"]["ppo"]
    assert ppo["runs"] == 2 and ppo["IQM_S"]["ci95"][0] <= ppo["IQM_S"]["point"] <= ppo["IQM_S"]["ci95"][1]
    assert res["aggregate"]["adaptive-tuned"]["IQM_S"]["point"] == pytest.approx(1.0)
    page = docs.read_text(encoding="utf-8")
    assert "### Aggregate normalised score" in page and "![score distributions](figures/profile.png)" in page
    assert page.endswith("## Kept section\n") and "old\n" not in page
    assert figure.is_file() and figure.stat().st_size > 1000

    bundle = results / "runs" / TASK / "ppo" / "seed0"
    assert evaluate.main(["--task", TASK, "--test-seeds", "3", "--policy", "zero", "adaptive-tuned",
                          "fixed-gain-tuned", "oracle", f"sb3:{bundle}"]) == 0
    table = capsys.readouterr().out
    assert "adaptive-tuned" in table and f"sb3:{bundle}" in table and "S = (J_zero - J)" in table
    assert train.main(["--task", TASK, "--timesteps", "100", "--out", str(tmp_path / "t"),
                       "--no-progress-bar"]) == 0
    assert (tmp_path / "t" / "final" / "model.zip").is_file()
    assert train.main(["--task", TASK, "--net-arch", "8"]) == 2  # the task fixes everything else
