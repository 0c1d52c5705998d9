"""The native learner: a compact torch PPO on the batched engine, one policy shared by every agent.

* :class:`PPOConfig` (:mod:`.config`): the hyperparameters;
* :func:`train` (:mod:`.trainer`): a run on a benchmark task (or env keywords), its learning curve
  and the saved policy (:mod:`consensus_env.policies`);
* :mod:`.learner`: collection and the PPO update (SB3's details: orthogonal initialisation,
  state-independent log-std, Adam eps 1e-5, gradient-norm clip, advantages normalised per
  minibatch; MAPPO's: ValueNorm, a centralised critic with n-independent global features; a
  GRU variant trained on chunks from stored states);
* :mod:`.envs`: the learner and residual interfaces' agent rows; :mod:`.policy`: export and the
  controllers that run a saved policy (``S`` on a task's seeds: :mod:`training.scoring`).

Throughput (``python -m training.perf.throughput --learners bound native-ppo``) and time to a
validation score (``python -m training.perf.time_to_score``) are measured in :mod:`training.perf`.
Only :mod:`.config` imports without torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from training.native.config import PPOConfig

if TYPE_CHECKING:
    from training.native.trainer import train, train_policy

__all__ = ["PPOConfig", "train", "train_policy"]


def __getattr__(name: str) -> Any:
    """``train`` and ``train_policy``, imported on first use (they need torch; the config does not)."""
    if name in ("train", "train_policy"):
        from training.native import trainer as module

        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
