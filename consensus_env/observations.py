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

The size, ``3 + 3D (+1) (+1)``, depends on the maximum degree, never on ``n``. With
``slots=D'`` (``D' >= D``) the layout has ``D'`` neighbour slots, the ones beyond the graph's
``D`` always padding (0, mask 0): a policy trained with ``D'`` slots acts unchanged on every graph
of maximum degree up to ``D'`` (:meth:`LocalObservation.pad` re-lays an observation of fewer slots).

The values observed are the state clipped to ``+-bound`` (:func:`clip_state`), so they stay
finite (also in float32) when an episode diverges. :meth:`LocalObservation.build` is the
definition; the compiled backend mirrors it (:mod:`consensus_env.backends.numba`) for the plain
layout.

Scale-free observations (``scale_free=True``, the benchmark tasks' default): the same layout,
with every state value relative to the agent's own state and divided by a per-episode scale
``s_i`` the agent knows locally, :func:`local_scale` (the RMS of its own and its neighbours'
initial values, exchanged once before the episode starts):

==========  ==========================================
``x``       ``x_i / s_i``
``r``       ``r_i / s_i``
``e``       ``(x_i - r_i) / s_i``
``x_nbr``   ``(x_j - x_i) / s_i`` (0 where masked)
``r_nbr``   ``(r_j - x_i) / s_i`` (0 where masked)
==========  ==========================================

each clipped to ``+-`` :data:`SCALE_FREE_CLIP`. ``x0 -> c x0`` (``c > 0``) leaves them unchanged
(``s_i -> c s_i``); the env's matching action scaling, ``u_i = action_gain * s_i * a_i``
(clipped by ``u_max``), makes any policy's closed loop equivariant to that scaling and a linear
policy's to every ``c != 0``. They are computed from the plain values (:attr:`LocalObservation.plain`,
where the network conditions write the received values) by :meth:`LocalObservation.rescale`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.checks import brief
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph

#: The most neighbour slots an observation may have (``max_degree``; a graph's own maximum degree aside).
MAX_SLOTS = 4096
#: Bound of the scale-free features: a state ``1e3`` times its scale away saturates them.
SCALE_FREE_CLIP = 1e3


def local_scale(graph: Graph, x0: NDArray[Any]) -> NDArray[np.float64]:
    """``s_i = sqrt(mean_{j in {i} + N(i)} x_j(0)^2)`` of ``x0 (B, n)``, shape ``(B, n)``, floored at
    the smallest positive float64: positively homogeneous (``s(c x0) = |c| s(x0)``) and local."""
    x0 = np.asarray(x0, dtype=np.float64)
    table = np.where(graph.neighbor_table >= 0, graph.neighbor_table, 0)
    live = graph.neighbor_table >= 0
    count = 1.0 + live.sum(axis=1)

    def scale_of(v: NDArray[np.float64]) -> NDArray[np.float64]:
        sq = v * v
        return np.sqrt((sq + np.sum(np.where(live, sq[:, table], 0.0), axis=2)) / count)

    with np.errstate(over="ignore", invalid="ignore"):
        s = scale_of(x0)
    if not np.all(np.isfinite(s)):  # squares overflow: the same formula on x0 / max|x0| of each row
        m = np.max(np.abs(x0), axis=1, keepdims=True)
        s = np.where(np.isfinite(s), s, m * scale_of(x0 / m))
    return np.maximum(s, np.finfo(np.float64).tiny)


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
        scale_free: the scale-free features (module docstring); :meth:`build` then needs ``scale``.
        slots: neighbour slots ``D'`` of the layout (``None``: the graph's maximum degree ``D``;
            else an int ``>= D``): the slots beyond ``D`` are padding.
    """

    def __init__(self, graph: Graph, *, prev_action: bool = False, time_feature: bool = False,
                 dtype: Any = np.float32, scale_free: bool = False, slots: int | None = None) -> None:
        self.graph = graph
        self.prev_action = bool(prev_action)
        self.time_feature = bool(time_feature)
        self.scale_free = bool(scale_free)
        self._plain: LocalObservation | None = None  # (see plain)
        self.dtype = np.dtype(dtype)
        d = graph.max_degree
        if slots is not None and (isinstance(slots, bool) or not isinstance(slots, (int, np.integer))
                                  or not d <= slots <= max(d, MAX_SLOTS)):
            raise InvalidParameterError(f"max_degree: neighbour slots must be an int from the graph's "
                                        f"maximum degree {d} to {max(d, MAX_SLOTS)}, got {brief(slots)}")
        #: the builder of the graph's own ``D`` slots when this one pads (``None`` otherwise)
        self.unpadded: LocalObservation | None = None
        if slots is not None and int(slots) > d:
            self.unpadded = LocalObservation(graph, prev_action=prev_action, time_feature=time_feature,
                                             dtype=dtype, scale_free=scale_free)
            d = int(slots)
        self.max_degree = d
        #: ``(n, D)`` neighbour table (padding points at agent 0) and static mask (1 real, 0 padding)
        table = np.full((graph.n, d), -1, dtype=np.int64)
        table[:, :graph.max_degree] = graph.neighbor_table
        self.table = np.where(table >= 0, table, 0)
        self.mask = (table >= 0).astype(self.dtype)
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
              mask: NDArray[Any] | None = None, scale: NDArray[Any] | None = None) -> NDArray[Any]:
        """Observations ``(B, n, size)`` from ``x, r (B, n)``, ``t (B,)``, ``prev_action (B, n)``.

        ``mask (B, n, D)`` overrides the static neighbour mask (link failures); masked slots
        read zero. ``scale (B, n)``: the agents' scales :func:`local_scale` (scale-free only).
        """
        if self.unpadded is not None:
            return self.pad(self.unpadded.build(x, r, t=t, horizon=horizon, prev_action=prev_action,
                                                mask=mask, scale=scale))
        if self.scale_free:
            if scale is None:
                raise InvalidParameterError("scale: scale-free observations need the agents' scales (B, n)")
            return self.rescale(self.plain.build(x, r, t=t, horizon=horizon, prev_action=prev_action,
                                                 mask=mask), scale)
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

    @property
    def plain(self) -> LocalObservation:
        """This builder's plain-valued float64 twin (the same layout without the scale-free
        features: what :meth:`rescale` reads); ``self`` for a plain builder."""
        if not self.scale_free:
            return self
        if self._plain is None:
            self._plain = LocalObservation(self.graph, prev_action=self.prev_action,
                                           time_feature=self.time_feature, dtype=np.float64,
                                           slots=self.max_degree)
        return self._plain

    def pad(self, obs: NDArray[Any], source: LocalObservation | None = None) -> NDArray[Any]:
        """``obs (..., source.size)`` in ``source``'s layout (default: :attr:`unpadded`, the graph's
        own slots) re-laid to this builder's: neighbour slots beyond the source's are padding (0,
        mask 0), the optional features follow. Returns a fresh array in this builder's dtype.

        Raises:
            InvalidParameterError: the source has more neighbour slots than this builder, or
                another set of optional features.
        """
        src = self.unpadded if source is None else source
        if src is None:
            return np.array(obs, dtype=self.dtype)
        if src.max_degree > self.max_degree:
            raise InvalidParameterError(f"max_degree: the observations have {src.max_degree} slots, "
                                        f"more than the {self.max_degree} of this layout")
        if (src.prev_action, src.time_feature) != (self.prev_action, self.time_feature):
            raise InvalidParameterError("observation: re-padding keeps the optional features; got "
                                        f"prev_action={src.prev_action}, time_feature={src.time_feature} for "
                                        f"{self.prev_action}, {self.time_feature}")
        obs = np.asarray(obs)
        out = np.zeros((*obs.shape[:-1], self.size), dtype=self.dtype)
        out[..., 0:3] = obs[..., 0:3]
        d = src.max_degree
        for name in ("x_nbr", "r_nbr", "mask"):
            start = self.slices[name].start
            out[..., start:start + d] = obs[..., src.slices[name]]
        for name in ("prev_u", "time"):
            if name in self.slices:
                out[..., self.slices[name]] = obs[..., src.slices[name]]
        return out

    def rescale(self, obs: NDArray[Any], scale: NDArray[Any]) -> NDArray[Any]:
        """The scale-free features (module docstring) from plain observations ``obs (B, n, size)``
        (the received neighbour values in place, as :mod:`consensus_env.channels` leaves them) and
        the scales ``scale (B, n)``; returns a fresh ``(B, n, size)`` array in this builder's dtype."""
        sl = self.slices
        src = np.asarray(obs, dtype=np.float64)
        out = src.copy()
        inv = 1.0 / np.asarray(scale, dtype=np.float64)
        x = src[:, :, 0]
        for name in ("x", "r", "e"):
            out[:, :, sl[name].start] = src[:, :, sl[name].start] * inv
        m = src[:, :, sl["mask"]]
        for name in ("x_nbr", "r_nbr"):
            out[:, :, sl[name]] = (src[:, :, sl[name]] - x[:, :, None]) * inv[:, :, None] * m
        end = sl["mask"].start
        np.clip(out[:, :, :end], -SCALE_FREE_CLIP, SCALE_FREE_CLIP, out=out[:, :, :end])
        return out.astype(self.dtype, copy=False)
