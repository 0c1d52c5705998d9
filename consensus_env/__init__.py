"""consensus_env: networked multiagent consensus with uncertain graph topologies, as an RL benchmark."""

from consensus_env import wrappers
from consensus_env.envs.consensus_v0 import env, parallel_env
from consensus_env.errors import (
    ConsensusEnvError,
    EpisodeEndedError,
    GraphError,
    InvalidActionError,
    InvalidParameterError,
    MemoryLimitError,
    UnknownParameterError,
)
from consensus_env.graphs import GRAPH_FAMILIES, Graph, make_graph
from consensus_env.registration import ENV_ID, GYM_ID, register_envs
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario
from consensus_env.simulate import Trajectory, simulate

register_envs()

__version__ = "0.1.0"

__all__ = [
    "ENV_ID",
    "GRAPH_FAMILIES",
    "GYM_ID",
    "ConsensusEnvError",
    "EpisodeEndedError",
    "Graph",
    "GraphError",
    "InvalidActionError",
    "InvalidParameterError",
    "MemoryLimitError",
    "Scenario",
    "Trajectory",
    "UnknownParameterError",
    "env",
    "list_scenarios",
    "make_graph",
    "make_scenario",
    "parallel_env",
    "simulate",
    "wrappers",
]
