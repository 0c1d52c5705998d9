"""The engine's typed per-row state (RowState) and fused-step constants (EnvConstants)."""

from __future__ import annotations

import copy
import pickle
from dataclasses import fields

import numpy as np
import pytest

from consensus_env.backends import EnvConstants, numba_available
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.envs.engine import RowState
from consensus_env.metrics import initial_spread
from consensus_env.observations import local_scale

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


@pytest.mark.parametrize("backend", BACKENDS)
def test_row_state_holds_what_the_public_attributes_show(backend: str) -> None:
    env = BatchedConsensusEnv("antagonistic", batch_size=3, max_cycles=7, reward="log_error", scale_free=True,
                              action_gain=4.0, backend=backend)
    rs = env.row_state
    assert isinstance(rs, RowState) and [f.name for f in fields(rs)] == [
        "steps", "started", "rngs", "x0", "x0_mean", "s0", "obs_scale", "u_gain", "prev_action", "xc", "rc"]
    for name in ("steps", "x0", "x0_mean", "obs_scale", "rngs"):
        assert getattr(env, name) is getattr(rs, name)
    env.seed_rows(np.array([0, 2]), [3, 5])
    env.reset_rows(np.array([0, 2]))
    assert rs.started.tolist() == [True, False, True] and rs.rngs[1] is None
    x0 = env.core.x[[0, 2]]  # (x = x0 right after the reset)
    np.testing.assert_array_equal(rs.x0[[0, 2]], x0)
    np.testing.assert_allclose(rs.x0_mean[[0, 2], 0], x0.mean(axis=1), rtol=1e-15)
    np.testing.assert_array_equal(rs.s0[[0, 2]], initial_spread(x0))
    np.testing.assert_array_equal(rs.obs_scale[[0, 2]], local_scale(env.scenario.graph, x0))
    np.testing.assert_array_equal(rs.u_gain[[0, 2]], np.minimum(4.0 * rs.obs_scale[[0, 2]], env.u_max))
    env.reset_rows(np.array([1]))
    a = np.random.default_rng(0).uniform(-2, 2, (3, env.n))
    env.step_observe(a)
    assert rs.steps.tolist() == [1, 1, 1]
    np.testing.assert_array_equal(env.prev_action, np.clip(a, -1, 1))
    assert env.prev_action is not env.prev_action  # a fresh copy per read
    np.testing.assert_array_equal(env.states(), np.concatenate([rs.xc, rs.rc], axis=1).astype(np.float32))


@pytest.mark.parametrize("backend", BACKENDS)
def test_copies_continue_bit_for_bit_and_share_no_row_state(backend: str) -> None:
    env = BatchedConsensusEnv("time-varying", batch_size=2, max_cycles=9, prev_action=True, backend=backend)
    env.seed_rows(range(2), [7, 8])
    env.reset_rows(np.arange(2))
    rng = np.random.default_rng(2)
    for _ in range(4):
        env.step_observe(rng.uniform(-1, 1, (2, env.n)))
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    for c in copies:
        for f in fields(RowState):
            mine, theirs = getattr(env.row_state, f.name), getattr(c.row_state, f.name)
            assert mine is not theirs and (f.name == "rngs" or not np.shares_memory(mine, theirs))
    for _ in range(12):
        a = rng.uniform(-1, 1, (2, env.n))
        outs = [e.step_observe(a) for e in (env, *copies)]
        for out in outs[1:]:
            for p, q in zip(outs[0], out, strict=True):
                np.testing.assert_array_equal(p, q)
        done = outs[0][4]
        if done.any():
            for e in (env, *copies):
                e.reset_rows(np.flatnonzero(done))


def test_env_constants_by_name_follow_max_cycles() -> None:
    env = BatchedConsensusEnv("paper-a", batch_size=1, dt=0.02, max_cycles=50, time_feature=True,
                              control_cost=0.5)
    c = env.env_constants
    assert isinstance(c, EnvConstants)
    assert c == EnvConstants(state_bound=env.state_bound, control_cost=0.5, horizon=1.0, max_cycles=50,
                             u_max=env.u_max, prev_action=False, time_feature=True)
    env.max_cycles = 20
    assert env.env_constants == c._replace(horizon=0.4, max_cycles=20)
