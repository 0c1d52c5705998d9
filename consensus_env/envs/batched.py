"""Where the engine and its helpers lived before the split; the names are re-exported from the
modules that hold them now (:mod:`~consensus_env.envs.engine`, :mod:`~consensus_env.envs.options`,
:mod:`~consensus_env.envs.spaces`, :mod:`~consensus_env.envs.history`, :mod:`~consensus_env.envs.views`)."""

from consensus_env.envs.engine import AGENT_PREFIX, STATE_CLIP, BatchedConsensusEnv, StepObserved, real_array
from consensus_env.envs.history import HISTORY_LENGTH, TrajectoryBuffer
from consensus_env.envs.options import (
    ENV_OPTIONS,
    MAX_CONTROL_COST,
    RESET_OPTIONS,
    EnvOptions,
    check_max_cycles,
    check_render_mode,
    check_reset_options,
    resolve_scenario,
)
from consensus_env.envs.views import EngineView, SingleEnvView

__all__ = [
    "AGENT_PREFIX", "ENV_OPTIONS", "HISTORY_LENGTH", "MAX_CONTROL_COST", "RESET_OPTIONS", "STATE_CLIP",
    "BatchedConsensusEnv", "EngineView", "EnvOptions", "SingleEnvView", "StepObserved", "TrajectoryBuffer",
    "check_max_cycles", "check_render_mode", "check_reset_options", "real_array", "resolve_scenario",
]
