"""The torch core, :class:`consensus_env.backends.torch.TorchConsensusCore` (re-exported here)."""

from consensus_env.backends.torch import TorchConsensusCore, default_device

__all__ = ["TorchConsensusCore", "default_device"]
