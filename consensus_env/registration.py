"""Gymnasium registration of ``consensus_env/Consensus-v0`` (run on ``import consensus_env``).

Entry points are strings, so registering imports nothing heavy. Because the id lives in the
``consensus_env`` namespace, ``gym.make("consensus_env:consensus_env/Consensus-v0")`` works in a
fresh interpreter: Gymnasium imports ``consensus_env`` first, which registers the id.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "consensus_env/Consensus-v0"
ENTRY_POINT = "consensus_env.envs.gym_env:ConsensusGymEnv"
VECTOR_ENTRY_POINT = "consensus_env.envs.vector_env:ConsensusVectorEnv"


def register_envs() -> None:
    """Register :data:`ENV_ID` (single and native vector entry points); idempotent."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, vector_entry_point=VECTOR_ENTRY_POINT)
