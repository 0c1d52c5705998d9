"""Classical controllers for consensus_env: the paper's adaptive controller first.

All share one protocol (:mod:`baselines.base`): ``reset()``, ``act(observations)`` on the
PettingZoo dicts, and SB3-style ``predict(observation, state, episode_start, deterministic)``
on batched local observations (rows = agents). Build them from an env (or
:func:`make_context`): ``AdaptiveController(env, k=..., gamma=...)``.
"""

from baselines.adaptive import (
    PAPER_GAMMA,
    PAPER_K,
    AdaptiveController,
    default_w_max,
    ideal_estimates,
    projected_euler_step,
    projection,
    projection_function,
)
from baselines.base import BaseController, ControlContext, Policy, agent_names, make_context
from baselines.oracle import OracleController
from baselines.simple import ConsensusProtocolController, FixedGainController, ZeroController, validate_gains

__all__ = [
    "PAPER_GAMMA",
    "PAPER_K",
    "AdaptiveController",
    "BaseController",
    "ConsensusProtocolController",
    "ControlContext",
    "FixedGainController",
    "OracleController",
    "Policy",
    "ZeroController",
    "agent_names",
    "default_w_max",
    "ideal_estimates",
    "make_context",
    "projected_euler_step",
    "projection",
    "projection_function",
    "validate_gains",
]
