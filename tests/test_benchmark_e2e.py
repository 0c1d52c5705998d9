"""The benchmark end to end on one task with a tiny budget track and two training seeds: run (and
resume), report, and consensus-eval --task re-scoring a run's saved policy to the JSON's J."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("matplotlib")

from consensus_env.benchmark import get_task, list_tasks, tracks
from training import benchmark, clone, learners
from training.benchmark_report import KEEP_MARKER
from training.evaluation import evaluate

TASK = "Paper3-v1"
TINY = tracks.Track(
    "tiny",
    1,
    "a CI track: 1% of the budget",
    0.01,
    curve_points=3,
    first_fraction=0.3,
    validation_count=4,
    training_seeds=2,
)


@pytest.fixture
def tiny_track(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(tracks.TRACKS, TINY.id, TINY)
    shipped = learners.native_config

    def config(name: str, track: str) -> dict[str, object]:  # the shipped config, smaller collections
        small = {"agent_rows": 12, "rollout_steps": 16, "minibatch": 96, "epochs": 2, "seq_len": 8}
        return (
            {**shipped(name, "sample-efficiency-v1"), **small} if track == TINY.id else shipped(name, track)
        )

    monkeypatch.setattr(learners, "native_config", config)
    monkeypatch.setattr(
        clone, "CloneConfig", functools.partial(clone.CloneConfig, rounds=2, episodes=4, epochs=2)
    )


def test_benchmark_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str], tiny_track: None) -> None:
    results = tmp_path / "results"
    algos = ["native-ppo", "native-gru", "native-residual", "clone-fixed-gain-tuned"]
    common = [
        "--results",
        str(results),
        "--tasks",
        TASK,
        "--test-seeds",
        "3",
        "--no-progress",
        "--tracks",
        TINY.id,
    ]
    assert benchmark.main(["list"]) == 0
    listing = capsys.readouterr().out
    assert all(t in listing for t in list_tasks()) and "consensus_env:consensus_env/Ring10-v1" in listing
    assert benchmark.main(["run", "--algos", *algos, "--seeds", "0-1", *common]) == 0
    out = capsys.readouterr().out
    assert "8 runs to do, 0 already done" in out
    task = get_task(TASK)
    for algo in algos:
        group = "ceiling" if algo.startswith("clone") else TINY.id
        for seed in (0, 1):
            folder = results / "runs" / TASK / group / algo / f"seed{seed}"
            scores = json.loads((folder / "scores.json").read_text())
            assert scores["task"] == TASK and scores["definition_hash"] == task.definition_hash()
            assert len(scores["episodes"]["primary"]) == 3 and set(scores["symmetry_J"]) >= {
                "negated",
                "shifted",
            }
            assert (folder / "policy" / "policy.json").is_file() and not (folder / "claim").exists()
            if group == TINY.id:
                assert len(scores["curve"]) == len(TINY.curve(task))
    assert benchmark.main(["run", "--algos", *algos, "--seeds", "0-1", *common]) == 0
    assert "0 runs to do, 8 already done" in capsys.readouterr().out  # resumed: nothing left

    docs = tmp_path / "docs" / "results.md"
    docs.parent.mkdir()
    docs.write_text(f"old\n{KEEP_MARKER}\n## Kept section\n", encoding="utf-8")
    assert benchmark.main(["report", "--results", str(results), "--docs", str(docs), "--reps", "200"]) == 0
    res = json.loads((results / "v1.json").read_text())
    assert res["schema"] == "consensus_env-benchmark-results/2" and res["suite"] == "v1"
    agg = res["aggregate"][TINY.id]["native-ppo"]
    assert agg["runs"] == 2 and agg["IQM_S"]["ci95"][0] <= agg["IQM_S"]["point"] <= agg["IQM_S"]["ci95"][1]
    assert len(agg["curve"]["IQM"]) == len(TINY.curve(task))
    assert res["aggregate"]["baselines"]["adaptive-tuned"]["IQM_S"]["point"] == pytest.approx(1.0)
    assert "clone-fixed-gain-tuned" in res["aggregate"]["ceiling"]
    run = next(r for r in res["runs"] if r["algo"] == "native-ppo")
    assert {"effort", "peak_input", "ise", "diverged"} <= set(run) and np.isfinite(run["effort"])
    page = docs.read_text(encoding="utf-8")
    assert "aggregate normalised score" in page and "figures/v1-learning-curves.png" in page
    assert "## Interface ceilings" in page and "effort" in page
    assert page.endswith("## Kept section\n") and "old\n" not in page
    assert (docs.parent / "figures" / "v1-learning-curves.png").stat().st_size > 1000

    # a run's saved policy re-scores to the J its scores.json holds, bit for bit
    folder = results / "runs" / TASK / TINY.id / "native-residual" / "seed0"
    shipped = json.loads((folder / "scores.json").read_text())
    out_json = tmp_path / "eval.json"
    assert (
        evaluate.main(
            ["--task", TASK, "--seeds", "3", "--policy", f"policy:{folder}", "--json", str(out_json)]
        )
        == 0
    )
    again = json.loads(out_json.read_text())
    assert again["summary"][-1]["J"] == shipped["J"]


def test_the_beyond_paper_section_judges_an_interval_above_one_only_with_the_tracks_seeds() -> None:
    from training.benchmark_report import _beyond_paper

    def runs(task: str, algo: str, scores: list[float]) -> list[dict[str, object]]:
        return [{"task": task, "track": "large-budget-v1", "algo": algo, "track_budget": True, "S": s}
                for s in scores]

    res = {
        "tasks": {"Ring10TV-v1": {"paper_theory": False}, "Ring10Sat-v2": {"paper_theory": False},
                  "Ring10-v1": {"paper_theory": True}},
        "runs": [*runs("Ring10TV-v1", "native-residual", [1.02, 1.03, 1.05, 1.04, 1.01]),
                 *runs("Ring10Sat-v2", "native-residual", [1.2, 1.3]),        # too few seeds for a verdict
                 *runs("Ring10TV-v1", "native-gru", [0.9, 1.1, 1.0, 1.2, 0.8]),  # straddles 1
                 *runs("Ring10-v1", "native-ppo", [2.0] * 5)],                 # inside the theory: not listed
    }
    page = "\n".join(_beyond_paper(res, reps=500))
    row = next(line for line in page.splitlines() if line.startswith("| Ring10TV-v1 | native-residual"))
    _, _, _, seeds, mean, interval, verdict, _ = row.split("|")
    lo, hi = (float(v) for v in interval.strip(" []").split(","))
    assert (int(seeds), float(mean), verdict.strip()) == (5, 1.03, "yes")
    assert 1.01 < lo < 1.03 < hi < 1.05  # a mean's bootstrap interval inside the data's range
    assert "| Ring10Sat-v2 | native-residual (large-budget-v1) | 2 | 1.250 |" in page
    assert "(5 seeds needed)" in page and "native-ppo" not in page
    assert "| Ring10TV-v1 | native-gru (large-budget-v1) | 5 | 1.000 |" in page and "| no |" in page
    assert page.rstrip().endswith("a learned row's interval lies above 1: Ring10TV-v1.")
