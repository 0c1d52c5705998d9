"""The env contract of the shells over one :class:`~consensus_env.envs.engine.BatchedConsensusEnv`.

Controllers read ``scenario``, ``dt``, ``max_cycles``, ``u_max``, ``observation_builder`` and, when
privileged, ``core`` from any environment; :class:`EngineView` forwards them to the engine the
shell holds in ``_engine``, :class:`SingleEnvView` adds ``render`` and ``close`` of row 0.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import gymnasium
import numpy as np
from numpy.typing import NDArray

from consensus_env.core import ConsensusCore
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario

if TYPE_CHECKING:
    from consensus_env.envs.engine import BatchedConsensusEnv


class EngineView:
    """The env contract (``scenario``, ``dt``, ``max_cycles``, ``u_max``, ``observation_builder``,
    ``core``) of a shell over a :class:`BatchedConsensusEnv` held in ``_engine``."""

    _engine: BatchedConsensusEnv

    @property
    def scenario(self) -> Scenario:
        """The :class:`Scenario` (graph, coefficient model, initial states)."""
        return self._engine.scenario

    @property
    def dt(self) -> float:
        """Step length in seconds."""
        return self._engine.dt

    @property
    def max_cycles(self) -> int:
        """Steps per episode; the episode is truncated after this many steps."""
        return self._engine.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._engine.max_cycles = value

    @property
    def u_max(self) -> float:
        """Actuator limit: action ``a`` in ``[-1, 1]`` applies ``u = u_max * a``."""
        return self._engine.u_max

    @property
    def observation_builder(self) -> LocalObservation:
        """The layout of each agent's local observation."""
        return self._engine.observation_builder

    @property
    def obs_slices(self) -> dict[str, slice]:
        """Field name -> slice of one agent's observation (``observation_builder.slices``, plus
        ``nbr_index``, ``edge_weight``, ``agent_index`` with ``graph_obs``)."""
        return self._engine.obs_slices

    @property
    def core(self) -> ConsensusCore:
        """PRIVILEGED: the dynamics core (true state and coefficients); only the oracle reads it."""
        return self._engine.core


class SingleEnvView(EngineView):
    """:class:`EngineView` of a single (B = 1) env: ``render`` and ``close`` of row 0."""

    render_mode: str | None

    def render(self) -> NDArray[np.uint8] | None:
        """An RGB frame ``(H, W, 3)`` for ``"rgb_array"``; draws a window for ``"human"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("You are calling render method without specifying any render mode.")
            return None
        return self._engine.render(0, self.render_mode)

    def close(self) -> None:
        self._engine.close()
