"""``consensus_v0``: the PettingZoo environment (parallel API native, AEC by conversion).

Module-level constructors follow PettingZoo's conventions::

    from consensus_env.envs import consensus_v0
    par = consensus_v0.parallel_env(scenario="paper-a")   # ParallelEnv
    aec = consensus_v0.env(scenario="paper-a")            # AECEnv (parallel_to_aec + OrderEnforcing)
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from consensus_env.envs.engine import REAL_KINDS, BatchedConsensusEnv
from consensus_env.envs.options import check_render_mode
from consensus_env.envs.views import SingleEnvView
from consensus_env.errors import EpisodeEndedError, InvalidActionError, InvalidParameterError
from consensus_env.scenarios import Scenario

__all__ = ["ConsensusParallelEnv", "env", "parallel_env", "raw_env"]

ROW = np.array([0])


class ConsensusParallelEnv(SingleEnvView, ParallelEnv[str, Any, NDArray[np.float32]]):
    r"""Networked multiagent consensus with uncertain graph dynamics (PettingZoo ``ParallelEnv``).

    ## Description

    ``n`` agents on an undirected graph each hold a scalar state ``x_i`` driven by the uncertain
    plant of the paper, ``dx_i/dt = -alpha_i(t) x_i + sum_{j~i} beta_ij(t) x_j + u_i``, and a
    known reference model ``dr_i/dt = -sum_{j~i} xi_ij (r_i - r_j)``, ``r(0) = x(0)``, which
    reaches the average consensus ``mean(x(0))``. The agents do not know ``alpha``, ``beta``; each
    sees only its own and its neighbours' values, and must make its state track its reference
    (so that all states agree on ``mean(x(0))``). ``scenario`` selects the graph, the
    coefficient model and the initial states (see :func:`consensus_env.list_scenarios`).
    Agents are ``"agent_0" .. "agent_{n-1}"``; they all act, and all end, together.

    ## Observation

    Agent ``i`` observes a ``float32`` vector (``obs_dtype``) of size ``3 + 3 D`` (``+1`` for
    ``prev_action``, ``+1`` for ``time_feature``), ``D`` = the graph's maximum degree: it depends
    on ``D``, never on ``n``. Neighbour slots hold the neighbours in increasing index order,
    padded with zeros and mask 0 (the layout of :class:`consensus_env.observations.LocalObservation`;
    ``B`` = ``min(divergence_bound, 1e15)``):

    | Index              | Observation                                   | Min  | Max |
    |--------------------|-----------------------------------------------|------|-----|
    | 0                  | own state ``x_i``                             | -B   | B   |
    | 1                  | own reference ``r_i``                         | -B   | B   |
    | 2                  | tracking error ``x_i - r_i``                  | -2B  | 2B  |
    | 3 .. 3+D-1         | neighbours' states ``x_j``                    | -B   | B   |
    | 3+D .. 3+2D-1      | neighbours' references ``r_j``                | -B   | B   |
    | 3+2D .. 3+3D-1     | neighbour mask (1 live slot, 0 padding)       | 0    | 1   |
    | 3+3D (optional)    | own previous action ``a_i`` (``prev_action``) | -1   | 1   |
    | next (optional)    | elapsed fraction ``t / (max_cycles dt)``      | 0    | 1   |

    With ``graph_obs=True`` (for graph neural networks) three static fields follow, read from
    the known reference graph: ``D`` neighbour indices ``j`` (``-1`` padding, in ``[-1, n-1]``),
    ``D`` reference weights ``xi_ij`` of those slots (0 padding) and the agent's own index ``i``
    (size ``+2D+1``). The observation stays one ``Box`` so every PettingZoo, Gymnasium and SB3
    checker accepts it; ``env.obs_slices`` maps each field name (``x``, ``r``, ``e``, ``x_nbr``,
    ``r_nbr``, ``mask``, ``prev_u``, ``time``, ``nbr_index``, ``edge_weight``, ``agent_index``)
    to its slice. :meth:`state` is the global ``(2n,)`` vector ``[x_0..x_{n-1}, r_0..r_{n-1}]``
    (``state_space``).

    ## Action

    ``Box(-1, 1, (1,), float32)`` per agent (a scalar is accepted too). The applied input is
    ``u_i = u_max * clip(a_i, -1, 1)`` with ``u_max`` from the scenario (default 10), held
    constant over the step (zero-order hold). A non-finite action, an action of the wrong
    shape, a missing action for a live agent, or an action for an agent that is not live raise
    :class:`~consensus_env.errors.InvalidActionError` naming the agent.

    ## Reward

    ``reward="local"`` (default): ``-(x_i - r_i)^2 - c a_i^2`` at the state after the step,
    with the normalised action ``a_i = u_i / u_max`` and ``c = control_cost = 0.01``.
    ``reward="shared"``: every agent gets ``-||x - mean(x) 1||^2 / n - c ||a||^2 / n`` (global
    disagreement). See :mod:`consensus_env.rewards`.

    ## Episode end

    * Truncation after ``max_cycles`` steps (``truncations[agent] = True`` for all agents).
    * Termination when the divergence guard trips (some ``|x_i| > divergence_bound``):
      ``terminations[agent] = True`` and ``infos[agent]["diverged"] = True``; the observation
      stays finite (clipped to ``+-B``).

    Then ``agents`` is empty; a further :meth:`step` raises
    :class:`~consensus_env.errors.EpisodeEndedError` (call :meth:`reset`). ``infos[agent]``
    carries the consensus metrics of the current state: ``t`` (s), ``disagreement``
    ``||x - mean(x)||``, ``tracking_error`` ``||x - r||``, ``final_error``
    ``max_i |x_i - mean(x(0))|`` (the paper's final error so far), ``diverged``.

    ## Arguments

    | Argument        | Default      | Meaning                                                   |
    |-----------------|--------------|-----------------------------------------------------------|
    | ``scenario``    | ``"paper-a"``| registered name or :class:`~consensus_env.Scenario`       |
    | ``dt``          | ``0.01``     | step length in seconds                                    |
    | ``max_cycles``  | ``1000``     | steps per episode                                         |
    | ``render_mode`` | ``None``     | ``"human"`` or ``"rgb_array"``                            |
    | ``prev_action`` | ``False``    | append the previous action to each observation            |
    | ``time_feature``| ``False``    | append ``t / (max_cycles dt)``                            |
    | ``graph_obs``   | ``False``    | append neighbour indices, weights ``xi_ij``, own index    |
    | ``max_degree``  | ``None``     | neighbour slots (``>= D``; the extra ones are padding)    |
    | ``scale_free``  | ``False``    | scale-free observations; ``u_i = min(g s_i, u_max) a_i``  |
    | ``action_gain`` | ``10.0``     | ``g`` of the scale-free actions                           |
    | ``reward``      | ``"local"``  | ``"local"``, ``"shared"`` or ``"log_error"``              |
    | ``control_cost``| ``0.01``     | ``c`` in the reward                                       |
    | ``obs_dtype``   | ``float32``  | ``float32`` or ``float64`` observations                   |
    | ``method``      | ``"auto"``   | integrator of the core: ``"auto"``, ``"exact"``, ``"rk4"``|
    | ``substeps``    | ``"auto"``   | RK4 substeps per step (``"auto"``: the fewest accurate)   |
    | any other       |              | a scenario override (:func:`~consensus_env.make_scenario`)|

    ``substeps="auto"`` picks the fewest RK4 substeps whose local error per substep is at most
    ``1e-6`` times the state's scale on every instance of the scenario
    (:func:`consensus_env.core.auto_substeps`: ``h Lambda <= 0.1592`` for a bound ``Lambda`` of
    the plant's and the reference model's rates), so any ``dt`` is integrated accurately;
    ``infos[agent]["substeps"]`` reports the number in use.

    Scenario overrides are any keyword of :func:`~consensus_env.make_scenario`, e.g.
    ``parallel_env("constant", graph="ring", n_agents=20, u_max=5.0)``.

    Unknown keywords raise :class:`~consensus_env.errors.UnknownParameterError` naming them.
    ``reset(seed=s)`` seeds the episode draws (coefficients, ``x0``) with
    ``gymnasium.utils.seeding.np_random(s)``; ``reset()`` continues the same generator;
    ``reset`` defines no ``options``; a dict of them is accepted and ignored, because PettingZoo's
    own API test passes arbitrary options (``{"options": 1}``) and requires ``reset`` to take them
    without a warning (the Gymnasium envs raise
    :class:`~consensus_env.errors.UnknownParameterError` for an unknown option).

    ## Version history

    * v0: initial release.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (PettingZoo's convention: a class-level dict)
        "name": "consensus_v0",
        "render_modes": ["human", "rgb_array"],
        "is_parallelizable": True,
        "render_fps": 50,
    }

    def __init__(self, scenario: Scenario | str = "paper-a", *, dt: float = 0.01, max_cycles: int = 1000,
                 render_mode: str | None = None, **options: Any) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self._engine = eng = BatchedConsensusEnv(scenario, batch_size=1, dt=dt, max_cycles=max_cycles,
                                                 where="consensus_v0.parallel_env", **options)
        self.possible_agents: list[str] = list(eng.agents)
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.observation_spaces: dict[str, gymnasium.spaces.Space[Any]] = dict.fromkeys(
            self.possible_agents, eng.agent_observation_space)
        self.action_spaces: dict[str, gymnasium.spaces.Space[Any]] = {
            a: eng.new_agent_action_space() for a in self.possible_agents}
        self.state_space = eng.state_space
        if self.render_mode is not None:
            eng.enable_history()

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        """The same (cached) space object on every call."""
        try:
            return self.observation_spaces[agent]
        except (KeyError, TypeError):
            raise self._unknown_agent(agent) from None

    def action_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        """The same (cached) ``Box(-1, 1, (1,), float32)`` object on every call."""
        try:
            return self.action_spaces[agent]
        except (KeyError, TypeError):
            raise self._unknown_agent(agent) from None

    def _unknown_agent(self, agent: Any) -> InvalidParameterError:
        names = self.possible_agents
        return InvalidParameterError(f"agent: {agent!r} is not an agent of this env; agents are "
                                     f"{names[0]!r} .. {names[-1]!r}")

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        eng = self._engine
        eng.reset_options(options, strict=False)  # (PettingZoo's API test passes arbitrary options)
        eng.seed_rows(ROW, [seed])
        eng.reset_rows(ROW)
        self.agents = self.possible_agents[:]
        if self.render_mode == "human":
            self.render()
        return self._observations(), self._infos()

    def step(self, actions: Mapping[str, Any]) -> tuple[
            dict[str, Any], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        agents = self.agents
        if not agents:
            raise EpisodeEndedError(
                "step: the episode has ended (every agent was terminated or truncated); call reset()"
            )
        o, rewards, term, trunc, _, _ = self._engine.step_observe(self._action_array(actions))
        terminated, truncated = bool(term[0]), bool(trunc[0])
        obs = dict(zip(self.possible_agents, o[0], strict=True))  # rows of a fresh (n, S)
        rew = dict(zip(agents, rewards[0].tolist(), strict=True))
        terms = dict.fromkeys(agents, terminated)
        truncs = dict.fromkeys(agents, truncated)
        infos = self._infos()
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rew, terms, truncs, infos

    def state(self) -> NDArray[Any]:
        """The global state ``(2n,)``: ``[x, r]`` (clipped to the state space)."""
        return self._engine.state(0)

    # ------------------------------------------------------------------ helpers
    def _observations(self) -> dict[str, Any]:
        eng = self._engine
        return dict(zip(self.possible_agents, eng.observe()[0], strict=True))  # rows of a fresh (n, S)

    def _infos(self) -> dict[str, dict[str, Any]]:
        base = self._engine.info(0)
        return {a: dict(base) for a in self.possible_agents}

    def _action_array(self, actions: Mapping[str, Any]) -> NDArray[np.float64]:
        """``(1, n)`` normalised actions from the dict, validated (finite: by ``step_observe``)."""
        eng = self._engine
        if type(actions) is not dict and not isinstance(actions, Mapping):  # (dict: skip the ABC check)
            raise InvalidActionError(f"actions: must be a dict agent -> action, got {type(actions).__name__}")
        agents = self.agents
        try:  # the common case in one pass; any problem is named below
            values = [actions[a] for a in agents] if len(actions) == len(agents) else None
        except KeyError:
            values = None
        if values is None:
            extra = [a for a in actions if a not in self._index]
            if extra:
                raise InvalidActionError(
                    f"action for {extra[0]!r}, which is not a live agent; live agents: {agents}")
            missing = [a for a in agents if a not in actions]
            raise InvalidActionError(f"no action for live agent(s) {missing}; every live agent must act")
        arr = None
        try:  # the batched conversion: every action a real numpy array or scalar (the one rule)
            if {v.dtype.kind for v in values} <= REAL_KINDS:
                arr = np.asarray(values)
        except (AttributeError, TypeError, ValueError):  # no dtype (Python numbers, lists), ragged
            arr = None
        n = eng.n
        if arr is None or arr.shape not in ((n,), (n, 1)):
            # the per-agent path: validates each action (shape, real dtype) naming its agent
            arr = np.array([self._one_action(a, v) for a, v in zip(agents, values, strict=True)])
        return arr.reshape(1, n).astype(np.float64, copy=False)

    def _one_action(self, agent: str, value: Any) -> float:
        a = self._engine.to_float_array(value, f"action for {agent}")
        if a.shape not in ((), (1,)):
            raise InvalidActionError(
                f"action for {agent}: must have shape (1,) (or be a scalar), got shape {a.shape}")
        return float(a.reshape(()))


def parallel_env(scenario: Scenario | str = "paper-a", *, dt: float = 0.01, max_cycles: int = 1000,
                 render_mode: str | None = None, **options: Any) -> ConsensusParallelEnv:
    """The PettingZoo ``ParallelEnv``; arguments in :class:`ConsensusParallelEnv`."""
    return ConsensusParallelEnv(scenario, dt=dt, max_cycles=max_cycles, render_mode=render_mode, **options)


class _ParallelToAEC(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec_wrapper`` with a typed error (instead of a bare ``assert``,
    which ``python -O`` strips) for an action given to an agent that is done."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if (self.terminations.get(agent) or self.truncations.get(agent)) and action is not None:
            raise InvalidActionError(f"action for {agent}, which is done (terminated or truncated); a done "
                                     "agent must be stepped with None (then call reset())")
        super().step(action)


def raw_env(scenario: Scenario | str = "paper-a", *, dt: float = 0.01, max_cycles: int = 1000,
            render_mode: str | None = None, **options: Any) -> AECEnv[str, Any, Any]:
    """The AEC form without order enforcing (``parallel_to_aec_wrapper`` of :func:`parallel_env`)."""
    return _ParallelToAEC(
        parallel_env(scenario, dt=dt, max_cycles=max_cycles, render_mode=render_mode, **options))


def env(scenario: Scenario | str = "paper-a", *, dt: float = 0.01, max_cycles: int = 1000,
        render_mode: str | None = None, **options: Any) -> AECEnv[str, Any, Any]:
    """The PettingZoo AEC env: :func:`raw_env` with ``OrderEnforcingWrapper`` (what
    ``pettingzoo.utils.parallel_to_aec`` builds). ``env.unwrapped`` is the parallel env."""
    return OrderEnforcingWrapper(
        raw_env(scenario, dt=dt, max_cycles=max_cycles, render_mode=render_mode, **options))
