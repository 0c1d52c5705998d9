"""Adapters to other RL libraries, imported lazily (their libraries are optional).

* :class:`SharedPolicyVecEnv` (``consensus_env.wrappers.sb3``) -- Stable-Baselines3 ``VecEnv``
  with one row per (environment, agent), for parameter-shared policies.
* :class:`ConsensusTorchEnv` (``consensus_env.wrappers.torchrl``) -- a batched multi-agent
  TorchRL ``EnvBase`` (``batch_size=[B]``, one agent group), for TorchRL and BenchMARL.
* :class:`ResidualPolicy`, :class:`ResidualEnv`, :class:`ResidualInterface`
  (``consensus_env.wrappers.residual``, numpy only) -- a learned, bounded correction on top of a
  classical controller, for evaluation and for training.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from consensus_env.wrappers.residual import ResidualEnv, ResidualInterface, ResidualPolicy
    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv
    from consensus_env.wrappers.torchrl import ConsensusTorchEnv

__all__ = ["ConsensusTorchEnv", "ResidualEnv", "ResidualInterface", "ResidualPolicy", "SharedPolicyVecEnv"]
RESIDUAL = ("ResidualEnv", "ResidualInterface", "ResidualPolicy")


def __getattr__(name: str) -> Any:
    if name == "SharedPolicyVecEnv":
        from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

        return SharedPolicyVecEnv
    if name == "ConsensusTorchEnv":
        from consensus_env.wrappers.torchrl import ConsensusTorchEnv

        return ConsensusTorchEnv
    if name in RESIDUAL:
        from consensus_env.wrappers import residual

        return getattr(residual, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
