"""Episodes of a benchmark task under a policy, and the one scoring function of a recorded run.

:func:`run_episodes` runs one episode per seed, all seeds as the rows of one
:class:`~consensus_env.envs.batched.BatchedConsensusEnv` (the engine the training envs use),
row ``b`` seeded ``seeds[b]``: the instance of a seed is the same for every policy (paired
seeding) and the same as the first episode of ``reset(seed=seeds[b])`` of any env of the task.
The loop is :func:`consensus_env.simulate.record` (the package's one episode loop); the scores
come from the recorded trajectory, :func:`score`.

Interfaces (:meth:`Task.make_env_kwargs`): a learned policy acts on the task's own
observations and actions (``"learner"``), a classical controller on the plain, float64 values
with ``u = u_max a`` (``"controller"``). The dynamics, instances and scores are the same; only
what the policy reads and how its action is scaled differ.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env import limits, metrics
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import clip_state
from consensus_env.simulate import BatchTrajectory, check_seeds, record

FloatArray = NDArray[np.float64]
#: Builds a policy (``reset()``, SB3-style ``predict``) for an env; ``None`` runs zero input.
PolicyFactory = Callable[[BatchedConsensusEnv], Any]


@dataclass(frozen=True)
class EpisodeScores:
    """Per-episode scores, arrays ``(N,)`` aligned with ``seeds`` (:func:`score`).

    Attributes:
        primary: the primary metric ``J`` (:func:`consensus_env.metrics.log_consensus_error`).
        final_error: ``max_i |x_i(T) - mean(x(0))| / s0`` (the paper's final error over the spread).
        ise: ``int_0^T mean_i (x_i - mean(x(0)))^2 dt / s0^2``.
        effort: ``int_0^T mean_i u_i^2 dt / s0^2`` (the held input: exact).
        peak_input: ``max_{t, i} |u_i| / s0``.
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
    effort: FloatArray
    peak_input: FloatArray

    def as_dict(self) -> dict[str, list[Any]]:
        return {f.name: list(v) if f.name == "seeds" else np.asarray(v).tolist()
                for f in fields(self) for v in [getattr(self, f.name)]}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> EpisodeScores:
        """The inverse of :meth:`as_dict` (scores written before ``effort`` and ``peak_input``
        existed read them as NaN)."""
        n = len(d["seeds"])
        nan = [float("nan")] * n
        return EpisodeScores(
            seeds=tuple(int(s) for s in d["seeds"]), primary=np.asarray(d["primary"], dtype=np.float64),
            final_error=np.asarray(d["final_error"], dtype=np.float64),
            ise=np.asarray(d["ise"], dtype=np.float64),
            episode_return=np.asarray(d["episode_return"], dtype=np.float64),
            diverged=np.asarray(d["diverged"], dtype=bool), steps=np.asarray(d["steps"], dtype=np.int64),
            effort=np.asarray(d.get("effort", nan), dtype=np.float64),
            peak_input=np.asarray(d.get("peak_input", nan), dtype=np.float64))


def score(traj: BatchTrajectory) -> EpisodeScores:
    """The scores of every row of a recorded run (:class:`~consensus_env.simulate.BatchTrajectory`
    of :func:`run_episodes` or :func:`~consensus_env.simulate.simulate_batch`): the primary metric
    and the secondary ones, from ``x`` clipped to the run's state bound (what the env's rewards
    read) and held from a diverged row's last step, and the input ``u`` it applied."""
    x = clip_state(traj.x, traj.bound)
    k = x.shape[0] - 1
    idx = np.minimum(np.arange(k + 1)[:, None], traj.steps[None, :])  # (K+1, B)
    held = np.take_along_axis(x, idx[:, :, None], axis=0)
    x0 = held[0]
    s0 = metrics.initial_spread(x0)
    n = x.shape[-1]
    mean0 = np.broadcast_to(np.mean(x0, axis=-1, keepdims=True)[None], held.shape)
    fin = np.asarray(metrics.final_error(held[-1], x0) / s0, dtype=np.float64)
    ise = np.asarray(metrics.tracking_ise(held, mean0, traj.t) / (n * s0 * s0), dtype=np.float64)
    u = traj.u
    effort = np.asarray(metrics.control_effort(u, traj.dt) / (n * s0 * s0), dtype=np.float64)
    peak = np.max(np.abs(u), axis=(0, 2)) / s0 if k else np.zeros_like(s0)
    returns = traj.returns if traj.returns is not None else np.full(len(s0), np.nan)
    return EpisodeScores(seeds=tuple(int(s) if s is not None else -1 for s in traj.seeds),
                         primary=metrics.log_consensus_error(x, traj.steps), final_error=fin, ise=ise,
                         episode_return=np.asarray(returns, dtype=np.float64), diverged=traj.diverged.copy(),
                         steps=traj.steps.copy(), effort=effort,
                         peak_input=np.asarray(peak, dtype=np.float64))


def run_episodes(env_kwargs: dict[str, Any], policy_factory: PolicyFactory | None, seeds: Sequence[int],
                 *, progress: Callable[[int], None] | None = None) -> EpisodeScores:
    """One episode per seed under the policy ``policy_factory(env)`` (``None``: zero input), scored.

    ``env_kwargs``: :meth:`Task.make_env_kwargs` (any :class:`BatchedConsensusEnv` keywords).
    The policy gets ``predict(obs (B n, S), episode_start=...)`` each step and its actions are
    clipped to ``[-1, 1]``; rows that ended (diverged) stay frozen, their scores held from their
    last step. ``progress`` is called with ``1`` after every step.
    """
    labels = check_seeds(list(seeds))
    if any(s is None for s in labels):
        raise InvalidParameterError("seeds: the benchmark's episodes need explicit seeds (ints >= 0)")
    b = len(labels)
    kw = dict(env_kwargs)
    max_cycles = int(kw.get("max_cycles", 1000))
    sc = kw.get("scenario")
    n = int(getattr(sc, "n_agents", 1))
    limits.check_trajectory(max_cycles, b, n, param="seeds")
    env = BatchedConsensusEnv(batch_size=b, where="run_episodes", **kw)
    env.seed_rows(range(b), labels)
    env.reset_rows(np.arange(b))
    policy = policy_factory(env) if policy_factory is not None else None
    try:
        traj = record(env, policy, seeds=labels, progress=progress)
    finally:
        env.close()
    return score(traj)
