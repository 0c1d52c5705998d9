"""The soak test in a reduced, CI-sized form (``python -m training.perf.soak`` runs the 10^6-step one).

Long runs of the vector env and of the SB3 adapter with many autoresets: the reset count is the
one computed here from the episode length, nothing non-finite appears, the reset state does not
drift (``reset(seed=s)`` after thousands of resets gives the bits of the first ``reset(seed=s)``
and of a fresh env, over a replayed episode too), and the Python heap does not grow (measured
with ``tracemalloc``, which sees numpy's buffers too).
"""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

from consensus_env.envs.vector_env import ConsensusVectorEnv
from training.perf.soak import format_result, main, proc_status_kb, soak


def test_vector_soak_counts_resets_and_does_not_drift() -> None:
    b, m, steps = 8, 5, 3000
    r = soak(
        steps=steps,
        num_envs=b,
        max_cycles=m,
        scenario="time-varying",
        overrides={"n_agents": 6},
        seed=3,
        view="vector",
        replay=4,
    )
    # next-step autoreset: a row runs m steps, then one step restarts it; plus the three explicit
    # resets of every row (the first replay, the soak's start, the replay after the soak)
    assert r.resets == b * (3 + steps // (m + 1))
    assert r.env_steps == b * steps and r.nonfinite == 0
    assert r.first_obs_equal and r.replay_equal and r.fresh_env_equal
    assert r.rss_start_mb > 0 and r.rss_end_mb > 0 and r.rss_peak_mb >= r.rss_end_mb
    assert "reset drift" in format_result(r)


def test_sb3_soak_counts_resets_and_does_not_drift() -> None:
    pytest.importorskip("stable_baselines3")
    b, m, steps = 3, 4, 800
    r = soak(
        steps=steps,
        num_envs=b,
        max_cycles=m,
        scenario="time-varying",
        overrides={"n_agents": 5, "antagonistic_fraction": 0.3},
        seed=5,
        view="sb3",
        replay=3,
    )
    # the SB3 adapter restarts a finished environment in the same step: period m
    assert r.resets == b * (3 + steps // m)
    assert r.nonfinite == 0 and r.first_obs_equal and r.replay_equal and r.fresh_env_equal


def test_heap_is_flat_over_many_steps_and_resets() -> None:
    """After a warm-up, thousands of steps with hundreds of resets leave the traced heap where it
    was: a leak of one small object per step (>= 25 bytes x 2000) would exceed the bound."""
    env = ConsensusVectorEnv(8, "time-varying", n_agents=6, max_cycles=7)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (2500, 8, 6)).astype(np.float32)
    for a in actions[:500]:
        env.step(a)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for a in actions[500:]:
            env.step(a)
        gc.collect()
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert after - before < 50_000, f"traced heap grew by {after - before} bytes over 2000 steps"


def test_rss_is_read_from_proc() -> None:
    rss = proc_status_kb("VmRSS")
    if rss < 0:
        pytest.skip("no /proc/self/status")
    assert 1_000 < rss < 100_000_000 and proc_status_kb("VmHWM") >= rss
    assert proc_status_kb("NoSuchField") == -1


def test_soak_command_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            ["--steps", "300", "--num-envs", "4", "--max-cycles", "6", "--set", "n_agents=4", "--no-progress"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "soak: OK" in out and "RSS start" in out and "resets" in out
