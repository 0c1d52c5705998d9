"""The shipped learned rows re-score from a checkout: every run under ``results/runs`` carries its policy
in the safe format (task id, definition hash, library versions), and scoring a few of them again with
``consensus-eval --task`` gives their ``scores.json``'s ``J``: exactly on the compiled kernels (the ``fast``
extra) the runs were scored on, closely on the plain numpy backend."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from consensus_env.backends import numba_available
from consensus_env.benchmark import get_task, get_track

ROOT = Path(__file__).resolve().parents[1]
RUNS = ROOT / "results" / "runs"
SCORES = sorted(RUNS.glob("*/*/*/seed*/scores.json"))

# one row of each kind: SB3 and native learners, both tracks, the residual interface, a ceiling clone
RESCORED = (
    "Paper3-v1/sample-efficiency-v1/ppo/seed0",
    "Paper3-v1/large-budget-v1/native-ppo/seed0",
    "Ring10-v1/sample-efficiency-v1/native-ppo/seed0",
    "Ring10TV-v1/large-budget-v1/native-residual/seed0",
    "Paper3-v1/ceiling/clone-fixed-gain-tuned/seed0",
)


def test_results_ship_learned_runs() -> None:
    assert len(SCORES) >= 10, "results/runs holds the shipped learned rows"


@pytest.mark.parametrize("scores_path", SCORES, ids=lambda p: str(p.parent.relative_to(RUNS)))
def test_every_shipped_run_carries_its_policy_for_its_task(scores_path: Path) -> None:
    task_id, track, algo, seed = scores_path.parent.relative_to(RUNS).parts
    scores = json.loads(scores_path.read_text(encoding="utf-8"))
    spec = json.loads((scores_path.parent / "policy" / "policy.json").read_text(encoding="utf-8"))
    assert (scores["algo"], spec["task"], f"seed{spec['origin']['seed']}") == (algo, task_id, seed)
    assert spec["definition_hash"] == get_task(task_id).definition_hash()
    assert {"consensus_env", "numpy", "torch"} <= set(spec["versions"])
    assert (scores_path.parent / "policy" / "weights.npz").is_file()
    assert np.isfinite(scores["J"])
    if track != "ceiling":
        assert len(scores["curve"]) == len(get_track(track).curve(get_task(task_id)))


@pytest.mark.parametrize("run", RESCORED)
def test_a_shipped_policy_re_scores_to_its_j(run: str, tmp_path: Path) -> None:
    from training.evaluation import evaluate

    folder = RUNS / run
    if not (folder / "scores.json").is_file():
        pytest.fail(f"{run}: the shipped run is missing")
    shipped = json.loads((folder / "scores.json").read_text(encoding="utf-8"))
    out = tmp_path / "eval.json"
    task_id = run.split("/")[0]
    assert evaluate.main(["--task", task_id, "--policy", f"policy:{folder}", "--no-progress",
                          "--json", str(out)]) == 0
    again = json.loads(out.read_text(encoding="utf-8"))["summary"][-1]["J"]
    if numba_available():
        assert again == shipped["J"]  # the compiled kernels the runs were scored on: bit for bit
    else:
        # the numpy backend rounds differently; the adaptive law's projection switches where an estimate
        # meets its bound, which lets round-off move J of the residual rows by up to ~1e-4 (as it moves the
        # baselines' own J between backends)
        assert again == pytest.approx(shipped["J"], rel=0, abs=1e-3)
