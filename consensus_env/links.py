"""Link processes: which links of the designed (plant) graph are up at each step, for ``B`` rows.

Every process acts on the ``m`` *undirected* links of the scenario's graph: a lost link ``{i, j}``
removes both directions, the plant couplings ``beta_ij`` and ``beta_ji`` and the neighbour values
``x_j`` (in agent ``i``'s observation) and ``x_i`` (in agent ``j``'s). The reference model keeps the
designed graph. The state ``s_k`` of step ``k`` holds over ``[t_k, t_k + dt)``: it is the one the
observation at ``t_k`` shows in its mask and the one the plant integrates with during the step.

Models (``Scenario.link_model``; parameters are :class:`~consensus_env.scenarios.Scenario` fields):

=============  ===============================================================================
``none``       every link always up (the paper's static network)
``bernoulli``  i.i.d. drop-outs: every step, each link is down with probability
               ``link_drop_prob = p`` in ``[0, 1]``, independently of everything else. Up-fraction
               ``1 - p``; up and down runs are geometric with means ``1 / p`` and ``1 / (1 - p)`` steps.
``markov``     two-state on/off chain per link, parametrised by its mean up and down times in
               SECONDS, ``link_mean_up = T_u`` and ``link_mean_down = T_d`` (each ``>= dt``). Per
               step an up link fails with probability ``dt / T_u`` and a down link recovers with
               probability ``dt / T_d``, so the dwell times are geometric in steps with means
               ``T_u / dt`` and ``T_d / dt`` steps (``T_u`` and ``T_d`` seconds). The chain starts
               in its stationary law: up with probability ``T_u / (T_u + T_d)``, which is also
               the long-run up-fraction.
``schedule``   deterministic switching through a list of graphs ``link_schedule = (G_0, ...,
               G_{K-1})``, each a set of undirected edges of the designed graph (a subgraph on the
               same node set, possibly disconnected), each held for ``link_schedule_period = T``
               seconds in turn, cyclically: step ``k`` uses ``G_{floor(k dt / T) mod K}``. To
               switch between arbitrary graphs, design the scenario on their union.
=============  ===============================================================================

Randomness: row ``b`` draws from its own generator ``rngs[b]`` (``reset_rows``: one
``random(m)`` for the initial state; ``advance``: one ``random(m)`` per step), nothing else.

Per-episode statistics (unit-weight Laplacian ``L(s)`` of the up links): ``connected_fraction``,
the fraction of the steps taken whose graph was connected (``lambda_2(L(s)) > 1e-9``), and
``mean_lambda2``, the time average of ``lambda_2(L(s_k))`` over those steps (before the first
step: the values of the current state). ``lambda_2`` costs one dense ``eigvalsh`` (``O(n^3)``)
per row whose link state changed, cached by state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.checks import brief, check_dt
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import Graph

LINK_MODELS: tuple[str, ...] = ("none", "bernoulli", "markov", "schedule")
CONNECTED_TOL = 1e-9
"""``lambda_2 > CONNECTED_TOL`` counts as connected (unit weights: a connected graph on ``n``
nodes has ``lambda_2 >= 4 / (n diam) >= 4 / n^2``)."""
_CACHE_SIZE = 4096
_MAX_SWITCHES_PER_STEP = 2.0**52  # dt / link_schedule_period
_LAPLACIAN_BYTES = 64 * 2**20  # (limits.py counts this much)

BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
EdgeSet = tuple[tuple[int, int], ...]


def lambda2_of(graph: Graph, up: BoolArray) -> FloatArray:
    """``lambda_2`` of the unit-weight Laplacian of the up links ``up (k, m)`` -> ``(k,)``;
    values ``<= CONNECTED_TOL`` (a disconnected graph, up to round-off) are reported as 0.
    The dense ``(n, n)`` Laplacians are built a few at a time (at most ``_LAPLACIAN_BYTES``)."""
    up = np.atleast_2d(up)
    k, n = up.shape[0], graph.n
    chunk = max(1, _LAPLACIAN_BYTES // (8 * n * n))
    if k > chunk:
        return np.concatenate([lambda2_of(graph, up[s:s + chunk]) for s in range(0, k, chunk)])
    lap = np.zeros((k, n, n))
    i, j = graph.edges[:, 0], graph.edges[:, 1]
    w = up.astype(np.float64)
    lap[:, i, j] = -w
    lap[:, j, i] = -w
    idx = np.arange(n)
    lap[:, idx, idx] = -lap.sum(axis=2)
    l2 = np.linalg.eigvalsh(lap)[:, 1]
    out: FloatArray = np.where(l2 > CONNECTED_TOL, l2, 0.0)  # round-off of a disconnected graph -> 0
    return out


def alternating_schedule(graph: Graph, groups: int = 2) -> tuple[tuple[tuple[int, int], ...], ...]:
    """Split the designed graph's edges round-robin into ``groups`` subgraphs (edge ``k`` goes to
    group ``k mod groups``): each is usually disconnected, their union is the graph (a jointly
    connected switching sequence for ``link_model="schedule"``)."""
    if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
        raise InvalidParameterError(f"groups: must be an int >= 1, got {groups!r}")
    edges = [(int(a), int(b)) for a, b in graph.edges.tolist()]
    return tuple(tuple(edges[g::groups]) for g in range(groups))


def schedule_masks(graph: Graph, schedule: Sequence[EdgeSet]) -> BoolArray:
    """``(K, m)`` up-masks of a schedule of edge sets (each a subset of ``graph.edges``)."""
    index = {(int(a), int(b)): k for k, (a, b) in enumerate(graph.edges.tolist())}
    masks = np.zeros((len(schedule), graph.m), dtype=bool)
    for g, edges in enumerate(schedule):
        for a, b in edges:
            key = (min(a, b), max(a, b))
            if key not in index:
                raise InvalidParameterError(
                    f"link_schedule: graph {g} has the edge {key}, which is not an edge of the designed "
                    f"graph {graph!r}; every scheduled graph must be a subgraph of it (design the scenario "
                    "on the union of the scheduled graphs)"
                )
            masks[g, index[key]] = True
    return masks


def check_rate(name: str, mean: float, dt: float) -> float:
    """Per-step switching probability ``dt / mean`` of a Markov link (``mean >= dt`` seconds)."""
    if not (math.isfinite(mean) and mean >= dt * (1 - 1e-12)):
        raise InvalidParameterError(
            f"{name}: a mean dwell time of {brief(mean)} s is shorter than the step dt={dt} s; the per-step "
            f"switching probability dt/{name} must be <= 1 (use {name} >= {dt})"
        )
    return min(1.0, dt / mean)


class LinkProcess:
    """The link states of ``B`` rows on one designed graph (see the module docstring).

    Args:
        graph: the designed graph (``m`` undirected links).
        batch_size: ``B``.
        dt: step length in seconds.
        model: one of :data:`LINK_MODELS` except ``"none"``.
        drop_prob: ``bernoulli``'s ``p``.
        mean_up, mean_down: ``markov``'s mean up and down times in seconds.
        schedule, period: ``schedule``'s edge sets and dwell time in seconds.

    State: ``up (B, m)`` bool, ``step_index (B,)`` steps since the row's reset.
    """

    def __init__(self, graph: Graph, *, batch_size: int, dt: float, model: str, drop_prob: float = 0.0,
                 mean_up: float = 1.0, mean_down: float = 1.0, schedule: Sequence[EdgeSet] | None = None,
                 period: float = 1.0) -> None:
        if model not in LINK_MODELS or model == "none":
            raise InvalidParameterError(f"link_model: a LinkProcess needs one of {list(LINK_MODELS[1:])}, "
                                        f"got {brief(model)}")
        dt = check_dt(dt)
        self.graph = graph
        self.batch_size = b = int(batch_size)
        self.dt = float(dt)
        self.model = model
        m = graph.m
        self.drop_prob = float(drop_prob)
        if model == "bernoulli" and not 0.0 <= self.drop_prob <= 1.0:
            raise InvalidParameterError(f"link_drop_prob: must be in [0, 1], got {brief(drop_prob)}")
        self.p_fail = self.p_recover = 0.0
        self.stationary_up = 1.0 - self.drop_prob
        if model == "markov":
            self.p_fail = check_rate("link_mean_up", float(mean_up), self.dt)
            self.p_recover = check_rate("link_mean_down", float(mean_down), self.dt)
            self.stationary_up = 1.0 / (1.0 + float(mean_down) / float(mean_up))  # T_u / (T_u + T_d)
        self.period = float(period)
        self._schedule = np.ones((1, m), dtype=bool)
        self._schedule_l2 = np.zeros(1)
        if model == "schedule":
            if not schedule:
                raise InvalidParameterError("link_schedule: the 'schedule' link model needs a non-empty "
                                            "list of graphs (edge lists)")
            if not (math.isfinite(self.period) and self.period > 0):
                raise InvalidParameterError(f"link_schedule_period: must be a number > 0 seconds, "
                                            f"got {brief(period)}")
            if not self.dt / self.period <= _MAX_SWITCHES_PER_STEP:
                raise InvalidParameterError(
                    f"link_schedule_period: {brief(period)} s is too short for dt={self.dt} s; allowed: "
                    f">= dt / 2**52 = {self.dt / _MAX_SWITCHES_PER_STEP:.3g} s (the schedule index "
                    "floor(k dt / period) must stay exact in float64)")
            self._schedule = schedule_masks(graph, schedule)
            self._schedule_l2 = lambda2_of(graph, self._schedule)
        self.up = np.ones((b, m), dtype=bool)
        self.step_index = np.zeros(b, dtype=np.int64)
        self.lambda2 = np.full(b, graph.lambda2)  # (B,) of the current state
        self._sum_connected = np.zeros(b)
        self._sum_lambda2 = np.zeros(b)
        self._cache: dict[bytes, float] = {}
        self._undirected = graph.undirected_index
        self._row, self._slot = graph.row, graph.slot

    # ------------------------------------------------------------------ transitions
    def _scheduled(self, steps: IntArray) -> IntArray:
        k = self._schedule.shape[0]
        # floor(k dt / T) mod K in float64 (fmod is exact), so no cast overflows for short periods
        idx: IntArray = np.fmod(np.floor(steps * self.dt / self.period + 1e-9), k).astype(np.intp)
        return idx

    def reset_rows(self, rows: IntArray, rngs: Sequence[np.random.Generator]) -> None:
        """Initial states of ``rows (k,)`` (row ``rows[i]`` draws from ``rngs[i]``); stats restart."""
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        m = self.graph.m
        self.step_index[rows] = 0
        self._sum_connected[rows] = 0.0
        self._sum_lambda2[rows] = 0.0
        if self.model == "schedule":
            self.up[rows] = self._schedule[0]
        else:
            p_up = self.stationary_up
            self.up[rows] = np.stack([g.random(m) < p_up for g in rngs])
        self._refresh(rows)

    def advance(self, rows: IntArray, rngs: Sequence[np.random.Generator]) -> None:
        """Account the current state of ``rows`` as one step taken, then move them to the next
        step's state (row ``rows[i]`` draws from ``rngs[i]``; other rows are untouched)."""
        rows = np.asarray(rows, dtype=np.intp)
        if rows.size == 0:
            return
        self._sum_connected[rows] += self.lambda2[rows] > CONNECTED_TOL
        self._sum_lambda2[rows] += self.lambda2[rows]
        self.step_index[rows] += 1
        if self.model == "schedule":
            self.up[rows] = self._schedule[self._scheduled(self.step_index[rows])]
        else:
            u = np.stack([g.random(self.graph.m) for g in rngs])  # (k, m)
            if self.model == "bernoulli":
                self.up[rows] = u >= self.drop_prob
            else:
                cur = self.up[rows]
                self.up[rows] = np.where(cur, u >= self.p_fail, u < self.p_recover)
        self._refresh(rows)

    def _refresh(self, rows: IntArray) -> None:
        """Recompute ``lambda2`` of ``rows`` from their states (cached by state)."""
        if self.model == "schedule":
            self.lambda2[rows] = self._schedule_l2[self._scheduled(self.step_index[rows])]
            return
        states = self.up[rows]
        keys = [np.packbits(s).tobytes() for s in states]
        vals = [self._cache.get(key) for key in keys]
        todo = [i for i, v in enumerate(vals) if v is None]
        if todo:
            if len(self._cache) + len(todo) > _CACHE_SIZE:
                self._cache.clear()
            for i, val in zip(todo, lambda2_of(self.graph, states[todo]).tolist(), strict=True):
                vals[i] = self._cache[keys[i]] = val
        self.lambda2[rows] = vals

    # ------------------------------------------------------------------ views
    def directed(self, rows: IntArray | slice = slice(None)) -> FloatArray:
        """``(k, E)`` float link state per directed edge (1 up, 0 down), for the core."""
        out: FloatArray = self.up[rows][:, self._undirected].astype(np.float64)
        return out

    def observation_mask(self, rows: IntArray | slice = slice(None), dtype: Any = np.float64) -> NDArray[Any]:
        """``(k, n, D)`` neighbour-slot mask: 1 where the slot's neighbour link is up, 0 where it
        is down or padded."""
        up = self.up[rows]
        g = self.graph
        mask = np.zeros((up.shape[0], g.n, g.max_degree), dtype=dtype)
        mask[:, self._row, self._slot] = up[:, self._undirected]
        return mask

    def connected(self, rows: IntArray | slice = slice(None)) -> BoolArray:
        """``(k,)`` whether each row's current graph is connected."""
        out: BoolArray = self.lambda2[rows] > CONNECTED_TOL
        return out

    def stats(self, rows: IntArray | slice = slice(None)) -> dict[str, FloatArray]:
        """Per-episode statistics of ``rows`` so far: ``connected_fraction`` and ``mean_lambda2``
        ``(k,)`` over the steps taken (the current state's values before the first step)."""
        steps = self.step_index[rows].astype(np.float64)
        l2 = self.lambda2[rows]
        some = steps > 0
        denom = np.where(some, steps, 1.0)
        frac = np.where(some, self._sum_connected[rows] / denom, (l2 > CONNECTED_TOL).astype(np.float64))
        mean = np.where(some, self._sum_lambda2[rows] / denom, l2)
        return {"connected_fraction": frac, "mean_lambda2": mean}


def make_link_process(scenario: Any, *, batch_size: int, dt: float) -> LinkProcess | None:
    """The scenario's link process, or ``None`` for ``link_model="none"``."""
    if scenario.link_model == "none":
        return None
    return LinkProcess(scenario.graph, batch_size=batch_size, dt=dt, model=scenario.link_model,
                       drop_prob=scenario.link_drop_prob, mean_up=scenario.link_mean_up,
                       mean_down=scenario.link_mean_down, schedule=scenario.link_schedule,
                       period=scenario.link_schedule_period)
