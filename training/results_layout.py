"""The benchmark's results folder: its layout and the schemas of its files (``consensus-benchmark``).

Under ``RESULTS`` (default ``results``)::

    runs/<task>/baselines.json                        the classical baselines (BASELINES_SCHEMA)
    runs/<task>/<track>/<learner>/seed<k>/policy/     the saved policy (safe format)
    runs/<task>/<track>/<learner>/seed<k>/train.json  the training summary (agent-steps, wall time, curve)
    runs/<task>/<track>/<learner>/seed<k>/scores.json the run's scores (RUN_SCHEMA)
    runs/<task>/ceiling/<learner>/seed<k>/...         the clone learners' runs (no track)
    runs/invocations.jsonl                            every ``run`` invocation: a start and an end record
    v1.json, v2.json                                  the report of each benchmark version (RESULTS_SCHEMA)
"""

from __future__ import annotations

from pathlib import Path

from training.learners import CLONE_LEARNERS

RUN_SCHEMA = "consensus_env-benchmark-run/2"
BASELINES_SCHEMA = "consensus_env-benchmark-baselines/2"
RESULTS_SCHEMA = "consensus_env-benchmark-results/2"
#: ``S``'s references: zero input (0) and the tuned paper controller (1).
REFERENCE = "adaptive-tuned"
FLOOR = "zero"
#: The clone learners' folder in place of a track.
CEILING = "ceiling"


def runs_root(results: str | Path) -> Path:
    return Path(results) / "runs"


def run_dir(results: str | Path, task_id: str, track: str, algo: str, seed: int) -> Path:
    """``runs/<task>/<track>/<algo>/seed<k>`` (``ceiling`` in place of the track for the clone learners)."""
    group = CEILING if algo in CLONE_LEARNERS else track
    return runs_root(results) / task_id / group / algo / f"seed{seed}"
