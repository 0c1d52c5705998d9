"""``consensus-benchmark run --executor ray``: the same runs sent to a (local) Ray cluster write the
same resumable layout as local processes, and score the same."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("ray")
pytest.importorskip("torch")

from training import benchmark

TASK = "Paper3-v1"


def test_ray_executor_writes_the_local_layout_and_the_same_scores(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = [
        "--tasks",
        TASK,
        "--algos",
        "native-ppo",
        "--budget",
        "1500",
        "--test-seeds",
        "2",
        "--no-progress",
    ]
    ray_dir, local_dir = tmp_path / "ray", tmp_path / "local"
    assert (
        benchmark.main(["run", "--executor", "ray", "--seeds", "0-1", "--results", str(ray_dir), *common])
        == 0
    )
    assert "2 runs to do" in capsys.readouterr().out
    assert benchmark.main(["run", "--seeds", "0", "--results", str(local_dir), *common]) == 0
    folder = Path("runs") / TASK / "sample-efficiency-v1" / "native-ppo"
    for seed in (0, 1):
        scores = json.loads((ray_dir / folder / f"seed{seed}" / "scores.json").read_text())
        assert (
            scores["task"] == TASK and (ray_dir / folder / f"seed{seed}" / "policy" / "weights.npz").is_file()
        )
    remote = json.loads((ray_dir / folder / "seed0" / "scores.json").read_text())
    local = json.loads((local_dir / folder / "seed0" / "scores.json").read_text())
    assert remote["J"] == local["J"] and remote["episodes"]["primary"] == local["episodes"]["primary"]
    assert (
        benchmark.main(["run", "--executor", "ray", "--seeds", "0-1", "--results", str(ray_dir), *common])
        == 0
    )
    assert "0 runs to do" in capsys.readouterr().out  # resumed from the same layout
