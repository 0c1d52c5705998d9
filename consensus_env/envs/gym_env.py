"""The centralized Gymnasium view: one agent controls all ``n`` inputs (``consensus_env/Consensus-v0``)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from consensus_env.checks import check_seed
from consensus_env.envs.engine import BatchedConsensusEnv
from consensus_env.envs.options import check_render_mode
from consensus_env.envs.views import SingleEnvView
from consensus_env.errors import EpisodeEndedError, InvalidActionError
from consensus_env.rewards import mean_over_agents
from consensus_env.scenarios import Scenario

ROW = np.array([0])


def stacked_observation_space(engine: BatchedConsensusEnv) -> gymnasium.spaces.Box:
    """The centralized observation space: the ``n`` local observations stacked and flattened,
    ``(n * obs_size,)``."""
    n, dtype = engine.n, engine.options.obs_dtype
    return gymnasium.spaces.Box(np.tile(engine.obs_low, n), np.tile(engine.obs_high, n), dtype=dtype)


class ConsensusGymEnv(SingleEnvView, gymnasium.Env[Any, NDArray[np.float32]]):
    r"""Networked multiagent consensus, centralized (Gymnasium ``Env``, id ``consensus_env/Consensus-v0``).

    ## Description

    The same problem as :class:`consensus_env.envs.consensus_v0.ConsensusParallelEnv` (same
    dynamics, scenarios, observations, rewards and episode ends), seen by one controller that
    sets all ``n`` inputs at once. It is the ``B = 1`` case of the vector env
    ``gym.make_vec("consensus_env/Consensus-v0", num_envs=B)``.

    ## Observation

    The ``n`` local observations stacked in agent order and flattened: ``(n * S,)`` ``float32``,
    ``S = 3 + 3 D (+1 prev_action) (+1 time_feature)``; ``obs.reshape(n, S)[i]`` is agent ``i``'s
    local observation, laid out as in the parallel env's table:

    | Index (within agent i's block)  | Observation                          | Min  | Max |
    |---------------------------------|--------------------------------------|------|-----|
    | 0, 1, 2                         | ``x_i``, ``r_i``, ``x_i - r_i``      | -B   | B (2B for the error) |
    | 3 .. 3+2D-1                     | neighbours' ``x_j``, then ``r_j``    | -B   | B   |
    | 3+2D .. 3+3D-1                  | neighbour mask                       | 0    | 1   |
    | optional                        | previous action, then ``t / T``      | -1/0 | 1   |

    ``B = min(divergence_bound, 1e15)``. With ``graph_obs=True`` each block also holds the
    agent's neighbour indices, reference weights ``xi_ij`` and own index (``obs_slices`` names
    every field), so ``obs.reshape(n, S)`` is a node-feature matrix with its adjacency lists.

    ## Action

    ``Box(-1, 1, (n,), float32)``: ``u = u_max * clip(a, -1, 1)`` (``u_max`` from the scenario).
    A wrong shape or a non-finite entry raises :class:`~consensus_env.errors.InvalidActionError`
    (naming the agent).

    ## Reward

    The mean over agents of the per-agent rewards: ``-(1/n) sum_i [(x_i - r_i)^2 + c a_i^2]``
    (``reward="local"``, ``c = control_cost = 0.01``) or the shared disagreement reward
    (``reward="shared"``), see :mod:`consensus_env.rewards`.

    ## Episode end

    ``truncated`` after ``max_cycles`` steps (the env truncates itself; no ``TimeLimit`` wrapper
    is registered); ``terminated`` with ``info["diverged"] = True`` when the divergence guard
    trips. Stepping after either raises :class:`~consensus_env.errors.EpisodeEndedError`.
    ``info``: ``t``, ``disagreement``, ``tracking_error``, ``final_error``, ``diverged``.

    ## Arguments

    As the parallel env: ``scenario="paper-a"``, ``dt=0.01``, ``max_cycles=1000``,
    ``render_mode`` (``"human"``, ``"rgb_array"``), the options ``prev_action``,
    ``time_feature``, ``graph_obs``, ``reward``, ``control_cost``, ``obs_dtype``, ``method``,
    ``substeps``, and any :func:`~consensus_env.make_scenario` override::

        gym.make("consensus_env/Consensus-v0", scenario="constant", n_agents=20, reward="shared")

    ## Version history

    * v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}  # noqa: RUF012

    def __init__(self, scenario: Scenario | str = "paper-a", *, dt: float = 0.01, max_cycles: int = 1000,
                 render_mode: str | None = None, **options: Any) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self._engine = eng = BatchedConsensusEnv(scenario, batch_size=1, dt=dt, max_cycles=max_cycles,
                                                 where="ConsensusGymEnv", **options)
        self.observation_space = stacked_observation_space(eng)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (eng.n,), dtype=np.float32)
        self._done = True
        if self.render_mode is not None:
            eng.enable_history()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        """Draw a new episode; ``options`` must be ``None`` or empty (none are defined)."""
        eng = self._engine
        eng.reset_options(options)
        super().reset(seed=check_seed(seed))  # (the one seed rule: gymnasium's own refuses numpy integers)
        eng.rngs[0] = self.np_random
        eng.reset_rows(ROW)
        self._done = False
        if self.render_mode == "human":
            self.render()
        return self._observation(), eng.info(0)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._done:
            raise EpisodeEndedError("step: the episode has ended (terminated or truncated); call reset()")
        eng = self._engine
        a = eng.to_float_array(action, "action")
        if a.shape != (eng.n,):
            raise InvalidActionError(f"action: must have shape ({eng.n},), one entry per agent "
                                     f"agent_0..agent_{eng.n - 1}; got shape {a.shape}")
        a = a[None]  # (finite: checked by step_observe, which names the agent)
        obs, rewards, term, trunc, _, _ = eng.step_observe(a)
        terminated, truncated = bool(term[0]), bool(trunc[0])
        self._done = terminated or truncated
        if self.render_mode == "human":
            self.render()
        return obs.reshape(-1), float(mean_over_agents(rewards)[0]), terminated, truncated, eng.info(0)

    def _observation(self) -> NDArray[Any]:
        return self._engine.observe().reshape(-1)
