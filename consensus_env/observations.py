"""Local observations: what agent ``i`` measures itself or hears from its neighbours.

Layout of one agent's vector (``D`` = the graph's maximum degree, neighbour slots in
increasing neighbour index, padded slots zero with mask 0):

=========================  ==========  =====================================================
slice                      name        meaning
=========================  ==========  =====================================================
``0``                      ``x``       own state ``x_i``
``1``                      ``r``       own reference state ``r_i``
``2``                      ``e``       tracking error ``x_i - r_i``
``3 : 3+D``                ``x_nbr``   neighbours' states ``x_j``
``3+D : 3+2D``             ``r_nbr``   neighbours' reference states ``r_j``
``3+2D : 3+3D``            ``mask``    1 where the slot holds a live neighbour, else 0
``3+3D`` (optional)        ``prev_u``  previous action of agent ``i``, in ``[-1, 1]``
last (optional)            ``time``    elapsed fraction of the episode ``t / T``
=========================  ==========  =====================================================

The size, ``3 + 3D (+1) (+1)``, depends on the maximum degree, never on ``n``.

The values observed are the state clipped to ``+-bound`` (:func:`clip_state`), so they stay
finite (also in float32) when an episode diverges. :meth:`LocalObservation.build` is the
definition; the compiled backend mirrors it (:mod:`consensus_env.backends.numba`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph


def clip_state(x: NDArray[Any], bound: float) -> NDArray[Any]:
    """``clip(x, -bound, bound)``: what the environments observe, reward and report of a state
    (``np.minimum`` / ``np.maximum``: the same values, without ``np.clip``'s Python layer)."""
    return np.minimum(np.maximum(x, -bound), bound)


class LocalObservation:
    """Builds the ``(B, n, size)`` local observations from core arrays ``(B, n)``.

    Args:
        graph: the communication graph.
        prev_action: append the agent's previous action.
        time_feature: append ``t / horizon``.
        dtype: output dtype (``float32`` for learning, ``float64`` for exact controllers).
    """

    def __init__(self, graph: Graph, *, prev_action: bool = False, time_feature: bool = False,
                 dtype: Any = np.float32) -> None:
        self.graph = graph
        self.prev_action = bool(prev_action)
        self.time_feature = bool(time_feature)
        self.dtype = np.dtype(dtype)
        d = graph.max_degree
        self.max_degree = d
        #: ``(n, D)`` neighbour table (padding points at agent 0) and static mask (1 real, 0 padding)
        self.table = np.where(graph.neighbor_table >= 0, graph.neighbor_table, 0)
        self.mask = (graph.neighbor_table >= 0).astype(self.dtype)
        self.slices: dict[str, slice] = {
            "x": slice(0, 1), "r": slice(1, 2), "e": slice(2, 3),
            "x_nbr": slice(3, 3 + d), "r_nbr": slice(3 + d, 3 + 2 * d),
            "mask": slice(3 + 2 * d, 3 + 3 * d),
        }
        size = 3 + 3 * d
        if self.prev_action:
            self.slices["prev_u"] = slice(size, size + 1)
            size += 1
        if self.time_feature:
            self.slices["time"] = slice(size, size + 1)
            size += 1
        self.size = size

    def build(self, x: NDArray[Any], r: NDArray[Any], *, t: NDArray[Any] | None = None,
              horizon: float = 1.0, prev_action: NDArray[Any] | None = None,
              mask: NDArray[Any] | None = None) -> NDArray[Any]:
        """Observations ``(B, n, size)`` from ``x, r (B, n)``, ``t (B,)``, ``prev_action (B, n)``.

        ``mask (B, n, D)`` overrides the static neighbour mask (link failures); masked slots
        read zero.
        """
        if x.ndim != 2 or x.shape[1] != self.graph.n or r.shape != x.shape:
            raise InvalidParameterError(f"x, r: must both have shape (B, n={self.graph.n}), "
                                        f"got {x.shape} and {r.shape}")
        b, n = x.shape
        d = self.max_degree
        out = np.empty((b, n, self.size), dtype=self.dtype)
        out[:, :, 0] = x
        out[:, :, 1] = r
        out[:, :, 2] = x - r
        m = self.mask if mask is None else mask
        out[:, :, 3:3 + d] = x[:, self.table] * m
        out[:, :, 3 + d:3 + 2 * d] = r[:, self.table] * m
        out[:, :, 3 + 2 * d:3 + 3 * d] = m
        if self.prev_action:
            out[:, :, self.slices["prev_u"].start] = 0.0 if prev_action is None else prev_action
        if self.time_feature:
            out[:, :, self.slices["time"].start] = 0.0 if t is None else (t / horizon)[:, None]
        return out
