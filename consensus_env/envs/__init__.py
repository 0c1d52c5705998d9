"""Environment shells over one batched engine (:class:`~consensus_env.envs.engine.BatchedConsensusEnv`).

* :mod:`consensus_env.envs.consensus_v0` -- PettingZoo ``parallel_env`` / ``env`` (AEC) / ``raw_env``.
* :class:`ConsensusGymEnv` -- the centralized Gymnasium env ``consensus_env/Consensus-v0``.
* :class:`ConsensusVectorEnv` -- its native vector env (``gym.make_vec(..., vectorization_mode=
  "vector_entry_point")``).
* :mod:`consensus_env.envs.render` -- the matplotlib renderer (imported lazily).
"""

from consensus_env.envs import consensus_v0
from consensus_env.envs.consensus_v0 import ConsensusParallelEnv
from consensus_env.envs.engine import BatchedConsensusEnv
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.envs.vector_env import ConsensusVectorEnv

__all__ = ["BatchedConsensusEnv", "ConsensusGymEnv", "ConsensusParallelEnv", "ConsensusVectorEnv",
           "consensus_v0"]
