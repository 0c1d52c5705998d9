"""The environments' spaces and observation layout: one agent's observation (the local fields of
:class:`~consensus_env.observations.LocalObservation`, then with ``graph_obs`` the static graph
fields), its bounds, the action and the global state."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.observations import SCALE_FREE_CLIP, LocalObservation
from consensus_env.scenarios import Scenario


def agent_action_space() -> gymnasium.spaces.Box:
    """A fresh ``Box(-1, 1, (1,), float32)`` (one object per agent, each seeded separately)."""
    return gymnasium.spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)


@dataclass(frozen=True)
class EnvSpaces:
    """One agent's observation layout and the spaces of an environment.

    ``obs_slices``: field name -> slice of one agent's observation (the builder's fields, then with
    ``graph_obs`` ``nbr_index``, ``edge_weight``, ``agent_index``); ``obs_size``; ``graph_block``
    ``(n, 2D + 1)`` in the observation dtype (neighbour indices with ``-1`` padding, ``xi`` per
    slot, own index) or ``None``; ``obs_low, obs_high (obs_size,)``; the cached spaces
    ``agent_observation_space``, ``agent_action_space`` and ``state_space`` (``[x, r]``, ``(2n,)``).
    """

    obs_slices: dict[str, slice]
    obs_size: int
    graph_block: NDArray[Any] | None
    obs_low: NDArray[Any]
    obs_high: NDArray[Any]
    agent_observation_space: gymnasium.spaces.Box
    agent_action_space: gymnasium.spaces.Box
    state_space: gymnasium.spaces.Box


def build_spaces(scenario: Scenario, builder: LocalObservation, *, graph_obs: bool, bound: float
                 ) -> EnvSpaces:
    """The :class:`EnvSpaces` of ``scenario`` observed by ``builder`` (its dtype), the state clipped
    to ``+-bound`` (the tracking error to ``+-2 bound``; the scale-free features of a scale-free
    builder to ``+-`` :data:`~consensus_env.observations.SCALE_FREE_CLIP`)."""
    dtype = builder.dtype
    graph, n, d = scenario.graph, scenario.n_agents, builder.max_degree
    slices: dict[str, slice] = dict(builder.slices)
    block: NDArray[Any] | None = None
    size = builder.size
    xi = scenario.xi_array()
    if graph_obs and float(xi.max()) > float(np.finfo(dtype).max):
        raise InvalidParameterError(
            f"xi: graph_obs observes the reference weights in obs_dtype={dtype.name}, whose largest value is "
            f"{float(np.finfo(dtype).max):.4g}; got max(xi) = {float(xi.max()):.4g} (use obs_dtype=float64)")
    if graph_obs:
        weight = np.zeros((n, d))
        weight[graph.row, graph.slot] = xi[graph.undirected_index]
        block = np.concatenate([graph.neighbor_table.astype(np.float64), weight,
                                np.arange(n, dtype=np.float64)[:, None]], axis=1).astype(dtype)
        slices.update(nbr_index=slice(size, size + d), edge_weight=slice(size + d, size + 2 * d),
                      agent_index=slice(size + 2 * d, size + 2 * d + 1))
        size += 2 * d + 1
    low, high = np.full(size, -bound), np.full(size, bound)
    low[slices["e"]], high[slices["e"]] = -2 * bound, 2 * bound
    if builder.scale_free:
        for key in ("x", "r", "e", "x_nbr", "r_nbr"):
            low[slices[key]], high[slices[key]] = -SCALE_FREE_CLIP, SCALE_FREE_CLIP
    ranges = {"mask": (0.0, 1.0), "prev_u": (-1.0, 1.0), "time": (0.0, 1.0),
              "nbr_index": (-1.0, n - 1.0), "agent_index": (0.0, n - 1.0),
              "edge_weight": (0.0, float(xi.max()))}
    for key, (lo, hi) in ranges.items():
        if key in slices:
            low[slices[key]], high[slices[key]] = lo, hi
    obs_low, obs_high = low.astype(dtype), high.astype(dtype)
    sb = np.full(2 * n, bound).astype(dtype)
    return EnvSpaces(slices, size, block, obs_low, obs_high,
                     gymnasium.spaces.Box(obs_low, obs_high, dtype=dtype), agent_action_space(),
                     gymnasium.spaces.Box(-sb, sb, dtype=dtype))
