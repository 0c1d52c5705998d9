"""Adapters to other RL libraries, imported lazily (their libraries are optional).

* :class:`SharedPolicyVecEnv` (``consensus_env.wrappers.sb3``) -- Stable-Baselines3 ``VecEnv``
  with one row per (environment, agent), for parameter-shared policies.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

__all__ = ["SharedPolicyVecEnv"]


def __getattr__(name: str) -> Any:
    if name == "SharedPolicyVecEnv":
        from consensus_env.wrappers.sb3 import SharedPolicyVecEnv

        return SharedPolicyVecEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
