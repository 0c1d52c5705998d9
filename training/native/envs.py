"""What the native learner steps: the engine's agent rows, on the learner or the residual interface.

Both :class:`LearnerEnv` (the task's own observations and actions) and
:class:`consensus_env.wrappers.residual.ResidualEnv` offer ``reset() -> obs (B n, S)`` and
``step(a (B n,)) -> (obs, rewards (B n,), terminated (B,), truncated (B,), done (B,))``, a finished
row restarted in the same step (its new episode's observations returned). Row ``b`` of training
seed ``s`` draws its episodes from the generator seeded ``train_seed_base(task, s) + b``
(:meth:`consensus_env.benchmark.Task.train_seed_base`).

:func:`global_features` are the centralised critic's extra inputs, ``(B, 2)``: the current term
of the ``"log_error"`` reward (:func:`consensus_env.metrics.log_error_term` of the clipped state,
i.e. minus the last reward) and ``t / T``; neither depends on ``n``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env import metrics
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.observations import clip_state

GLOBAL_FEATURES = 2


class LearnerEnv:
    """An engine with ``agent_rows`` on the learner interface, with the stepping of the module
    docstring (``obs_slices``: the engine's; no ``extras``). After a step, ``final`` is ``None`` or
    ``(rows (k,), obs (k n, S))``: the engine rows whose episode ended and their final observations,
    before the restart (what bootstrapping the value at a time limit reads)."""

    final: tuple[NDArray[np.intp], NDArray[Any]] | None = None

    extras: tuple[str, ...] = ()

    def __init__(self, engine: BatchedConsensusEnv) -> None:
        self.engine = engine
        self.n = engine.n
        self.batch_size = engine.batch_size
        self.rows = self.batch_size * self.n
        self.size = engine.obs_size
        self.observation_builder = engine.observation_builder
        self.obs_slices = engine.obs_slices
        self._all = np.arange(self.batch_size)

    def reset(self) -> NDArray[Any]:
        self.engine.reset_rows(self._all)
        return self.engine.observe().reshape(self.rows, -1)

    def step(self, actions: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any], NDArray[np.bool_],
                                                   NDArray[np.bool_], NDArray[np.bool_]]:
        eng = self.engine
        obs, rewards, terminated, truncated, done, any_done = eng.step_observe(actions)
        self.final = None
        if any_done:
            rows = np.flatnonzero(done)
            by_env = obs.reshape(self.batch_size, self.n, -1)
            self.final = (rows, by_env[rows].reshape(len(rows) * self.n, -1).copy())
            eng.reset_rows(rows)
            by_env[rows] = eng.observe(rows)
        return obs, rewards, terminated, truncated, done


def global_features(engine: BatchedConsensusEnv) -> NDArray[np.float32]:
    """``(B, 2)``: the current log-error term and ``t / T`` of every row (module docstring)."""
    x = clip_state(engine.core.x, engine.state_bound)
    term = metrics.log_error_term(x, engine.x0_mean, metrics.initial_spread(engine.x0))
    h = engine.horizon
    out = np.empty((engine.batch_size, GLOBAL_FEATURES), dtype=np.float32)
    out[:, 0] = term
    out[:, 1] = np.minimum(engine.core.t, h) / h
    return out
