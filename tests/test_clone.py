"""The interface ceilings' cloning (training.clone): DAgger's observation normaliser and its fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from consensus_env.benchmark import get_task
from training.clone import CloneConfig, clone


def _stats(out: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(out / "weights.npz", allow_pickle=False) as w:
        return w["obs_mean"].copy(), w["obs_var"].copy()


def test_dagger_keeps_the_experts_normaliser_and_fits_on_an_unstable_plant(tmp_path: Path) -> None:
    # Ring10Sat-v2 is open-loop unstable: the round-1 clone drives rows far out; the normaliser must
    # stay the expert's (round 0), so the aggregate still separates the states the expert visits.
    task = get_task("Ring10Sat-v2")
    base = task.train_seed_base(0)
    one = clone(task, "fixed-gain-tuned", seed=0, seed_base=base, out=tmp_path / "one",
                config=CloneConfig(rounds=1, episodes=16, epochs=10))
    two = clone(task, "fixed-gain-tuned", seed=0, seed_base=base, out=tmp_path / "two",
                config=CloneConfig(rounds=2, episodes=16, epochs=10))
    assert two["agent_steps"] == 2 * one["agent_steps"]
    m1, v1 = _stats(tmp_path / "one")
    m2, v2 = _stats(tmp_path / "two")
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_array_equal(v1, v2)
    assert two["train_mse"] < 0.01  # labels in [-1, 1], the tuned law bang-bang
