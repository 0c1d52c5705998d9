"""Episodes of a benchmark task under a policy, scored by the primary metric and the secondary ones.

:func:`run_episodes` runs one episode per seed, all seeds as the rows of one
:class:`~consensus_env.envs.batched.BatchedConsensusEnv` (the engine the training envs use),
row ``b`` seeded ``seeds[b]``: the instance of a seed is the same for every policy (paired
seeding) and the same as the first episode of ``reset(seed=seeds[b])`` of any env of the task.

Interfaces (:meth:`Task.make_env_kwargs`): a learned policy acts on the task's own
observations and actions (``"learner"``: scale-free), a classical controller on the plain,
float64 values with ``u = u_max a`` (``"controller"``). The dynamics, instances and scores are
the same; only what the policy reads and how its action is scaled differ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env import metrics
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidActionError, InvalidParameterError

FloatArray = NDArray[np.float64]
#: Builds a policy (``reset()``, SB3-style ``predict``) for an env; ``None`` runs zero input.
PolicyFactory = Callable[[BatchedConsensusEnv], Any]


@dataclass(frozen=True)
class EpisodeScores:
    """Per-episode scores, arrays ``(N,)`` aligned with ``seeds``.

    Attributes:
        primary: the primary metric ``J`` (:func:`consensus_env.metrics.log_consensus_error`).
        final_error: ``max_i |x_i(T) - mean(x(0))| / s0`` (the paper's final error over the spread).
        ise: ``int_0^T RMS_i (x_i - mean(x(0)))^2 dt / s0^2``.
        episode_return: the undiscounted return of the env's reward (agents' mean).
        diverged: the divergence guard ended the episode.
        steps: steps the episode ran.
    """

    seeds: tuple[int, ...]
    primary: FloatArray
    final_error: FloatArray
    ise: FloatArray
    episode_return: FloatArray
    diverged: NDArray[np.bool_]
    steps: NDArray[np.int64]

    def as_dict(self) -> dict[str, list[Any]]:
        return {"seeds": list(self.seeds), "primary": self.primary.tolist(),
                "final_error": self.final_error.tolist(), "ise": self.ise.tolist(),
                "episode_return": self.episode_return.tolist(), "diverged": self.diverged.tolist(),
                "steps": self.steps.tolist()}


def secondary_scores(x: FloatArray, steps: NDArray[np.int64], dt: float) -> tuple[FloatArray, FloatArray]:
    """``(final_error, ise)`` of runs ``x (K+1, B, n)`` (a diverged run holds its last state)."""
    k = x.shape[0] - 1
    idx = np.minimum(np.arange(k + 1)[:, None], steps[None, :])  # (K+1, B)
    held = np.take_along_axis(x, idx[:, :, None], axis=0)
    x0 = held[0]
    s0 = metrics.initial_spread(x0)
    mean0 = np.broadcast_to(np.mean(x0, axis=-1, keepdims=True)[None], held.shape)
    fin = metrics.final_error(held[-1], x0) / s0
    t = np.arange(k + 1) * dt
    ise = metrics.tracking_ise(held, mean0, t) / (x.shape[-1] * s0 * s0)
    return np.asarray(fin, dtype=np.float64), np.asarray(ise, dtype=np.float64)


def run_episodes(env_kwargs: dict[str, Any], policy_factory: PolicyFactory | None, seeds: Sequence[int],
                 *, progress: Callable[[int], None] | None = None) -> EpisodeScores:
    """One episode per seed under the policy ``policy_factory(env)`` (``None``: zero input).

    ``env_kwargs``: :meth:`Task.make_env_kwargs` (any :class:`BatchedConsensusEnv` keywords).
    The policy gets ``predict(obs (B n, S), episode_start=...)`` each step and its actions are
    clipped to ``[-1, 1]``; rows that ended (diverged) keep being stepped frozen, their scores
    are held from their last step. ``progress`` is called with ``1`` after every step.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise InvalidParameterError("seeds: need at least one seed")
    b = len(seeds)
    env = BatchedConsensusEnv(batch_size=b, where="run_episodes", **env_kwargs)
    n, k = env.n, env.max_cycles
    env.seed_rows(range(b), list[int | None](seeds))
    env.reset_rows(np.arange(b))
    policy = policy_factory(env) if policy_factory is not None else None
    if policy is not None:
        policy.reset()
    bound = env.state_bound
    xs = np.empty((k + 1, b, n))
    xs[0] = np.clip(env.core.x, -bound, bound)
    ret = np.zeros(b)
    done = np.zeros(b, dtype=bool)
    steps = np.full(b, k, dtype=np.int64)
    obs = env.observe()
    zeros = np.zeros((b, n))
    for step in range(k):
        if policy is None:
            a = zeros
        else:
            act, _ = policy.predict(obs.reshape(b * n, -1), episode_start=np.full(b * n, step == 0),
                                    deterministic=True)
            a = np.asarray(act, dtype=np.float64).reshape(b, n)
            if not np.all(np.isfinite(a)):
                raise InvalidActionError("policy: predict returned NaN or inf actions")
        rewards, terminated, _ = env.step(a)
        ret += np.where(done, 0.0, rewards.mean(axis=1))
        xs[step + 1] = np.clip(env.core.x, -bound, bound)
        newly = terminated & ~done
        steps[newly] = step + 1
        done |= terminated
        if progress is not None:
            progress(1)
        if done.all():
            xs[step + 2:] = xs[step + 1]
            if progress is not None:
                progress(k - step - 1)
            break
        obs = env.observe()
    env.close()
    fin, ise = secondary_scores(xs, steps, env.dt)
    return EpisodeScores(seeds=tuple(seeds), primary=metrics.log_consensus_error(xs, steps), final_error=fin,
                         ise=ise, episode_return=ret, diverged=done, steps=steps)
