"""RLlib ``MultiAgentEnv`` adapter over the PettingZoo parallel env (new API stack).

Why not ``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv``: it builds its agent
ids as ``set(env.agents)`` and its spaces from that set, so the agent order is whatever the
string hash gives (``PYTHONHASHSEED``-dependent) instead of ``agent_0..agent_{n-1}``; it sets
only the old-stack ``observation_space`` / ``action_space`` dicts, not the new stack's
``observation_spaces`` / ``action_spaces``; and it never updates ``agents`` after ``reset``.
This adapter keeps the env's order everywhere, fills both APIs, and passes the env's
termination (divergence) and truncation (``max_cycles``) through with the ``"__all__"`` keys.

Requires ``ray[rllib]`` (the ``distributed`` extra); importing this module without Ray raises
``ImportError`` with the install hint.
"""

from __future__ import annotations

from typing import Any

try:
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
except ImportError as exc:  # pragma: no cover - exercised only without ray
    raise ImportError(
        "consensus_env.wrappers.rllib needs ray[rllib]: pip install 'consensus_env[distributed]'"
    ) from exc


class ConsensusMultiAgentEnv(MultiAgentEnv):
    """``consensus_env.parallel_env(**config)`` as an RLlib multi-agent env.

    Args:
        config: keyword arguments of :func:`consensus_env.parallel_env` (``scenario``, ``dt``,
            ``max_cycles``, observation options, scenario overrides). RLlib passes its
            ``env_config`` here.

    Agents, their order and spaces are the PettingZoo env's: ``possible_agents`` is
    ``["agent_0", ..., "agent_{n-1}"]``. The contract attributes (``scenario``, ``dt``,
    ``max_cycles``, ``u_max``, ``observation_builder``) are forwarded.
    """

    def __init__(self, config: dict[str, Any] | None = None) -> None:
        import consensus_env

        self.par_env = consensus_env.parallel_env(**dict(config or {}))
        self.possible_agents = list(self.par_env.possible_agents)
        self.agents = list(self.possible_agents)
        self.observation_spaces = {a: self.par_env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: self.par_env.action_space(a) for a in self.possible_agents}
        super().__init__()
        import gymnasium

        # old-stack fallbacks, in the same order
        self.observation_space = gymnasium.spaces.Dict(self.observation_spaces)
        self.action_space = gymnasium.spaces.Dict(self.action_spaces)

    # the env contract, for controllers built from this env
    @property
    def scenario(self) -> Any:
        return self.par_env.scenario

    @property
    def dt(self) -> float:
        return float(self.par_env.dt)

    @property
    def max_cycles(self) -> int:
        return int(self.par_env.max_cycles)

    @property
    def u_max(self) -> float:
        return float(self.par_env.u_max)

    @property
    def observation_builder(self) -> Any:
        return self.par_env.observation_builder

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, infos = self.par_env.reset(seed=seed, options=options)
        self.agents = list(self.par_env.agents)
        return dict(obs), dict(infos or {})

    def step(self, action_dict: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any],
                                                         dict[str, Any], dict[str, Any]]:
        obs, rew, term, trunc, infos = self.par_env.step(action_dict)
        self.agents = list(self.par_env.agents)
        done = not self.agents
        terminateds: dict[str, Any] = dict(term)
        truncateds: dict[str, Any] = dict(trunc)
        terminateds["__all__"] = done and any(term.values())
        truncateds["__all__"] = done and not terminateds["__all__"]
        return dict(obs), {a: float(r) for a, r in rew.items()}, terminateds, truncateds, dict(infos)

    def render(self) -> Any:
        return self.par_env.render()

    def close(self) -> None:
        self.par_env.close()
