"""Undirected communication graphs: construction by name or from data, validation, spectra.

A :class:`Graph` stores its ``m`` undirected edges once, as pairs ``(i, j)`` with ``i < j``,
and its ``E = 2 m`` *directed* edges in CSR order: directed edge ``k`` couples agent
``row[k]`` to its neighbour ``col[k]``, sorted by ``(row, col)``. Per-edge arrays of the
dynamics (``beta`` of shape ``(B, E)``) use this order, so for the paper's 3-agent line the
directed edges are ``(0,1), (1,0), (1,2), (2,1)``: the paper's ``beta_12, beta_21, beta_23, beta_32``.

Inputs and what they mean (:func:`make_graph`):

* an edge list ``[(i, j), ...]``: the undirected edges; orientation and repeats do not matter.
* a 0/1 adjacency matrix: the undirected edges. A symmetric matrix with other non-negative
  entries is a *weighted* graph: ``A[i, j] > 0`` is an edge of weight ``A[i, j]``.
* a ``networkx.Graph``: its edges; if any edge has a ``"weight"`` attribute, the graph is
  weighted (networkx's default 1 where an edge has none). A ``networkx.MultiGraph``: parallel
  edges collapse into one edge whose weight is the sum of theirs, each counting networkx's
  default 1 where it has no ``"weight"`` (the Laplacian networkx computes for the multigraph,
  weighted or not); a multigraph without parallel edges or weights is unweighted.
  Directed graphs (``DiGraph``, ``MultiDiGraph``) are refused: the paper's graph is undirected,
  and ``G.to_undirected()`` makes one explicitly.

A weighted graph's weights (:attr:`Graph.weights`, each ``> 0``) are the reference model's
``xi`` of a scenario on it that gives no ``xi`` of its own; they do not enter the plant, whose
couplings ``beta`` are drawn or given separately. Other edge attributes are ignored.

Size: cheap checks run first (node labels in range, self-loops, nodes in no edge), then the
memory estimate of :mod:`consensus_env.limits`, then construction; so a label of ``2**40`` or
``n_agents=3_000_000_000`` is refused at once with a typed error rather than exhausting memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, TypeGuard

import networkx as nx
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from numpy.typing import NDArray

from consensus_env import checks, limits
from consensus_env.checks import brief
from consensus_env.errors import GraphError, InvalidParameterError, reject_unknown

GRAPH_FAMILIES: tuple[str, ...] = (
    "line",
    "ring",
    "star",
    "complete",
    "grid",
    "erdos-renyi",
    "small-world",
    "scale-free",
)
_RANDOM_FAMILIES = {"erdos-renyi", "small-world", "scale-free"}
#: Parameters of each family and their type (numpy integers and floats are accepted too).
FAMILY_PARAMS: dict[str, dict[str, type]] = {
    "grid": {"rows": int},
    "erdos-renyi": {"p": float},
    "small-world": {"k": int, "p": float},
    "scale-free": {"m": int},
}
_MAX_RESAMPLES = 1000
#: Largest node label of an edge list given as floats (integers beyond it are not exact).
_MAX_FLOAT_LABEL = 2.0**53

GraphLike = Any  # str | Graph | nx.Graph | edge list | (n, n) adjacency matrix


@dataclass(frozen=True, eq=False)
class Graph:
    """A connected, undirected, simple graph on nodes ``0..n-1``, optionally edge-weighted.

    Attributes:
        n: number of nodes (agents), at least 2.
        edges: ``(m, 2)`` int array of undirected edges, each row ``i < j``, sorted. Given
            edges may repeat and have either orientation (they are deduplicated), except in a
            weighted graph, where each undirected edge must be given once.
        name: a label for display (the family name, or ``"custom"``).
        weights: ``None`` (unweighted), or ``(m,)`` positive finite edge weights aligned with
            :attr:`edges` (given aligned with the edges as passed): the reference weights
            ``xi`` of a scenario that sets none (see the module docstring).
    """

    n: int
    edges: NDArray[np.int64]
    name: str = "custom"
    weights: NDArray[np.float64] | None = None
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        edges = _edge_array(self.edges)
        _validate(self.n, edges)
        object.__setattr__(self, "n", int(self.n))
        edges = np.sort(edges, axis=1)
        weights = None if self.weights is None else _weights(self.weights, edges)
        if weights is None:
            edges = np.unique(edges, axis=0)
        else:
            order = np.lexsort((edges[:, 1], edges[:, 0]))
            edges, weights = edges[order], weights[order]
            weights.setflags(write=False)
        edges.setflags(write=False)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "_hash", hash((self.n, edges.tobytes(),
                                                None if weights is None else weights.tobytes())))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Graph):
            return NotImplemented
        if (self.weights is None) != (other.weights is None):
            return False
        return self.same_topology(other) and (self.weights is None or other.weights is None
                                              or np.array_equal(self.weights, other.weights))

    def __hash__(self) -> int:
        return self._hash

    def __repr__(self) -> str:
        return f"Graph(name={self.name!r}, n={self.n}, m={self.m}{', weighted' if self.weighted else ''})"

    def same_topology(self, other: Graph) -> bool:
        """Whether ``other`` has the same nodes and edges (weights aside)."""
        return self.n == other.n and np.array_equal(self.edges, other.edges)

    @property
    def weighted(self) -> bool:
        """Whether the graph carries edge weights (:attr:`weights`)."""
        return self.weights is not None

    @property
    def m(self) -> int:
        """Number of undirected edges."""
        return int(self.edges.shape[0])

    @property
    def num_directed_edges(self) -> int:
        """``E = 2 m``, the length of per-directed-edge arrays such as ``beta``."""
        return 2 * self.m

    @cached_property
    def _csr(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        both = np.concatenate([self.edges, self.edges[:, ::-1]], axis=0)
        order = np.lexsort((both[:, 1], both[:, 0]))
        both = both[order]
        row, col = both[:, 0].copy(), both[:, 1].copy()
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        np.cumsum(np.bincount(row, minlength=self.n), out=indptr[1:])
        for a in (row, col, indptr):
            a.setflags(write=False)
        return row, col, indptr

    @property
    def row(self) -> NDArray[np.int64]:
        """``(E,)`` receiving agent ``i`` of each directed edge ``i <- j``."""
        return self._csr[0]

    @property
    def col(self) -> NDArray[np.int64]:
        """``(E,)`` neighbour ``j`` of each directed edge ``i <- j``."""
        return self._csr[1]

    @property
    def indptr(self) -> NDArray[np.int64]:
        """``(n + 1,)`` CSR offsets: agent i's directed edges are ``indptr[i]:indptr[i+1]``."""
        return self._csr[2]

    @cached_property
    def degrees(self) -> NDArray[np.int64]:
        """``(n,)`` node degrees ``d_i``."""
        d = np.diff(self.indptr)
        d.setflags(write=False)
        return d

    @property
    def max_degree(self) -> int:
        return int(self.degrees.max())

    @cached_property
    def reverse_edge(self) -> NDArray[np.int64]:
        """``(E,)`` index of directed edge ``j <- i`` for each directed edge ``i <- j``."""
        key = self.row * self.n + self.col
        rev_key = self.col * self.n + self.row
        out = np.searchsorted(key, rev_key)
        out.setflags(write=False)
        return out

    @cached_property
    def undirected_index(self) -> NDArray[np.int64]:
        """``(E,)`` index into :attr:`edges` of the undirected edge each directed edge belongs to."""
        lo = np.minimum(self.row, self.col)
        hi = np.maximum(self.row, self.col)
        key = lo * self.n + hi
        out = np.searchsorted(self.edges[:, 0] * self.n + self.edges[:, 1], key)
        out.setflags(write=False)
        return out

    @cached_property
    def slot(self) -> NDArray[np.int64]:
        """``(E,)`` position of neighbour ``col[k]`` in agent ``row[k]``'s sorted neighbour list."""
        out = np.arange(self.num_directed_edges) - self.indptr[self.row]
        out.setflags(write=False)
        return out

    @cached_property
    def neighbor_table(self) -> NDArray[np.int64]:
        """``(n, max_degree)`` neighbours of each agent in increasing order, padded with ``-1``."""
        table = np.full((self.n, self.max_degree), -1, dtype=np.int64)
        table[self.row, self.slot] = self.col
        table.setflags(write=False)
        return table

    def neighbors(self, i: int) -> NDArray[np.int64]:
        """Sorted neighbours of agent ``i``."""
        return self.col[self.indptr[i] : self.indptr[i + 1]]

    def adjacency(self, weights: NDArray[np.floating[Any]] | None = None) -> NDArray[np.float64]:
        """Dense ``(n, n)`` adjacency; ``weights`` of shape ``(m,)`` weight the undirected edges
        (default: unit weights, also for a weighted graph: pass ``graph.weights`` for those)."""
        w = np.ones(self.m) if weights is None else np.asarray(weights, dtype=np.float64)
        a = np.zeros((self.n, self.n))
        a[self.edges[:, 0], self.edges[:, 1]] = w
        a[self.edges[:, 1], self.edges[:, 0]] = w
        return a

    def laplacian(self, weights: NDArray[np.floating[Any]] | None = None) -> NDArray[np.float64]:
        """Dense ``(n, n)`` Laplacian ``D - A`` of :meth:`adjacency` with ``weights``."""
        a = self.adjacency(weights)
        return np.diag(a.sum(axis=1)) - a

    @cached_property
    def lambda2(self) -> float:
        """Algebraic connectivity: the second-smallest eigenvalue of the unit-weight Laplacian
        (> 0 when connected)."""
        return float(np.linalg.eigvalsh(self.laplacian())[1])

    def to_networkx(self) -> nx.Graph:
        """The graph as a ``networkx.Graph`` (weights, if any, as the ``"weight"`` attribute)."""
        g = nx.Graph()
        g.add_nodes_from(range(self.n))
        if self.weights is None:
            g.add_edges_from(map(tuple, self.edges.tolist()))
        else:
            w = self.weights.tolist()
            g.add_weighted_edges_from((i, j, wk) for (i, j), wk in zip(self.edges.tolist(), w, strict=True))
        return g


def _is_int(v: Any) -> TypeGuard[int | np.integer[Any]]:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _edge_array(edges: Any) -> NDArray[np.int64]:
    """``edges`` as an ``(m, 2)`` int64 array (integer labels, or floats that are whole numbers)."""
    try:
        arr = np.asarray(edges)
    except ValueError:  # ragged
        raise GraphError("graph: edges must be pairs (i, j) of node labels") from None
    if arr.size % 2:
        raise GraphError(f"graph: edges must be pairs (i, j), got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and _whole_labels(arr)):
            raise GraphError(f"graph: edges must be integer node labels, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False).reshape(-1, 2)


def _whole_labels(arr: NDArray[Any]) -> bool:
    """Whether float labels are whole numbers that int64 holds exactly (up to 2**53)."""
    with np.errstate(invalid="ignore"):
        return bool(np.all(np.isfinite(arr)) and np.all(np.mod(arr, 1) == 0)
                    and float(np.abs(arr).max(initial=0.0)) <= _MAX_FLOAT_LABEL)


def _weights(weights: Any, edges: NDArray[np.int64]) -> NDArray[np.float64]:
    """Validated ``(m,)`` float64 weights of ``edges (m, 2)`` (``i <= j`` rows), each edge once."""
    try:
        w = np.array(weights, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise GraphError(f"graph: weights must be numbers, one per edge, got {brief(weights)}") from None
    if w.shape != (edges.shape[0],):
        raise GraphError(f"graph: weights must be one number per edge ({edges.shape[0]}), "
                         f"got shape {w.shape}")
    bad = np.flatnonzero(~(np.isfinite(w) & (w > 0)))
    if bad.size:
        k = int(bad[0])
        raise GraphError(f"graph: edge {tuple(edges[k].tolist())} has weight {float(w[k])!r}; edge weights "
                         "are the reference weights xi and must be finite and > 0 (drop an edge of weight 0)")
    if np.unique(edges, axis=0).shape[0] != edges.shape[0]:
        raise GraphError("graph: a weighted graph must list each undirected edge once (repeated or "
                         "reversed edges would be ambiguous); add parallel weights up first")
    return w


def _validate(n: int, edges: NDArray[np.int64]) -> None:
    """Raise :class:`GraphError` unless ``edges (m, 2)`` make a connected simple graph on ``0..n-1``.

    The checks run cheapest first and allocate nothing of size ``n`` before the node count is
    known to be covered by the edges (``n <= 2 m``), so a huge ``n`` fails at once."""
    if not _is_int(n):
        raise GraphError(f"graph: n must be an int, got {type(n).__name__}")
    if n < 2:
        raise GraphError(f"graph: needs at least 2 nodes, got n={n}")
    if edges.size and (edges.min() < 0 or edges.max() >= n):
        raise GraphError(f"graph: node labels must be integers 0..{n - 1}, got edge labels "
                         f"from {int(edges.min())} to {int(edges.max())}")
    loops = edges[edges[:, 0] == edges[:, 1]]
    if loops.size:
        raise GraphError(f"graph: self-loop at node {int(loops[0, 0])}; self-loops are not allowed")
    used = np.unique(edges)
    if used.size < n:  # some node is in no edge: O(m), whatever n is
        raise GraphError(f"graph: disconnected (nodes {_first_missing(used, n)} are in no edge); "
                         "the paper requires a connected graph")
    limits.check_memory(limits.graph_bytes(n, edges.shape[0]), param="graph",
                        what=f"a graph of {brief(n)} nodes and {edges.shape[0]} edges")
    adj = scipy.sparse.coo_matrix((np.ones(edges.shape[0], dtype=np.int8), (edges[:, 0], edges[:, 1])),
                                  shape=(n, n)).tocsr()
    _, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
    unreached = np.flatnonzero(labels != labels[0])
    if unreached.size:
        more = "..." if unreached.size > 5 else ""
        raise GraphError(
            f"graph: disconnected (nodes {unreached[:5].tolist()}{more} are not reachable from node 0); "
            "the paper requires a connected graph"
        )


def _first_missing(used: NDArray[np.int64], n: int, k: int = 5) -> str:
    """The first ``k`` labels in ``0..n-1`` not in the sorted ``used``, as ``[a, b, ...]``."""
    out: list[int] = []
    prev = -1
    for v in [*used.tolist(), n]:
        while prev + 1 < v and len(out) < k:
            prev += 1
            out.append(prev)
        if len(out) >= k:
            break
        prev = v
    total = n - used.size
    return f"{out}{'...' if total > len(out) else ''}"


def _from_networkx(g: nx.Graph, name: str = "custom") -> Graph:
    if g.is_directed():
        raise GraphError(f"graph: a networkx {type(g).__name__} was given; an undirected nx.Graph is "
                         "required (G.to_undirected() keeps an edge where either direction exists)")
    nodes = list(g.nodes)
    n = len(nodes)
    integral = all(_is_int(v) for v in nodes)
    if not integral or {int(v) for v in nodes} != set(range(n)):
        raise GraphError(
            f"graph: node labels must be the integers 0..{n - 1}; got {nodes[:5]}... "
            "(use networkx.convert_node_labels_to_integers)"
        )
    triples = list(g.edges(data="weight"))  # (u, v, weight or None); a MultiGraph: one per parallel edge
    pairs = np.array([(int(u), int(v)) for u, v, _ in triples], dtype=np.int64).reshape(-1, 2)
    unweighted = all(w is None for _, _, w in triples)
    if unweighted and not g.is_multigraph():
        return Graph(n, pairs, name=name)
    values: list[float] = []
    for u, v, w in triples:
        if w is None:
            w = 1.0  # networkx's default weight
        if isinstance(w, bool) or not isinstance(w, (int, float, np.integer, np.floating)):
            raise GraphError(f"graph: edge ({u}, {v}) has a 'weight' attribute {brief(w)}; edge weights must "
                             "be numbers > 0 (they are the reference weights xi)")
        values.append(float(w))
    pairs = np.sort(pairs, axis=1)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    if unweighted and edges.shape[0] == pairs.shape[0]:  # a MultiGraph without parallel edges
        return Graph(n, edges, name=name)
    bad = [k for k, w in enumerate(values) if not (math.isfinite(w) and w > 0)]
    if bad:  # named by the given edge, before parallel weights are summed
        u, v, _ = triples[bad[0]]
        raise GraphError(f"graph: edge ({u}, {v}) has weight {values[bad[0]]!r}; edge weights are the "
                         "reference weights xi and must be finite and > 0")
    summed = np.zeros(edges.shape[0])
    np.add.at(summed, inverse.reshape(-1), values)  # parallel edges add up
    return Graph(n, edges, name=name, weights=summed)


def _from_adjacency(a: NDArray[Any]) -> Graph:
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise GraphError(f"graph: an adjacency matrix must be square (n, n), got shape {a.shape}")
    if not (a.dtype == bool or np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise GraphError(f"graph: adjacency entries must be real numbers (0 or 1, or edge weights >= 0), "
                         f"got dtype {a.dtype}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        i, j = np.argwhere(~(np.isfinite(a) & (a >= 0)))[0]
        raise GraphError(f"graph: adjacency entries must be 0 or 1, or finite edge weights >= 0; "
                         f"got A[{i},{j}] = {float(a[i, j])!r}")
    if not np.array_equal(a, a.T):
        i, j = np.argwhere(a != a.T)[0]
        raise GraphError(f"graph: adjacency is asymmetric (A[{i},{j}] != A[{j},{i}]); "
                         "the graph must be undirected")
    if np.any(np.diag(a)):
        i = int(np.flatnonzero(np.diag(a))[0])
        raise GraphError(f"graph: self-loop at node {i} (nonzero diagonal entry)")
    iu, ju = np.nonzero(np.triu(a, 1))
    weights = None if np.isin(a, (0, 1)).all() else a[iu, ju].astype(np.float64)
    return Graph(int(a.shape[0]), np.stack([iu, ju], axis=1), weights=weights)


def _family_params(name: str, n: int, params: dict[str, Any]) -> dict[str, Any]:
    """Validated parameters of family ``name`` on ``n`` nodes, defaults filled in."""
    if name == "ring" and n < 3:
        raise InvalidParameterError(f"n_agents: a ring needs at least 3 agents, got {n}")
    if name == "grid":
        rows = params.get("rows")
        if rows is None:
            rows = max(r for r in range(1, math.isqrt(n) + 1) if n % r == 0)
        if not _is_int(rows) or rows < 1 or n % rows:
            raise InvalidParameterError(f"rows: must be a positive divisor of n_agents={n}, "
                                        f"got {brief(rows)}")
        return {"rows": int(rows)}
    if name == "erdos-renyi":
        p = params.get("p", min(1.0, 2.0 * math.log(n) / n))
        if not _is_real(p) or not 0.0 < p <= 1.0:
            raise InvalidParameterError(f"p: edge probability must be a finite number in (0, 1], "
                                        f"got {brief(p)}")
        return {"p": float(p)}
    if name == "small-world":
        k = params.get("k", min(4, n - 1))
        p = params.get("p", 0.1)
        if not _is_int(k) or not 2 <= k < n:
            raise InvalidParameterError(f"k: small-world neighbours must be an int in [2, {n - 1}], "
                                        f"got {brief(k)}"
                                        + (" (small-world needs n_agents >= 3)" if n < 3 else ""))
        if not _is_real(p) or not 0.0 <= p <= 1.0:
            raise InvalidParameterError(f"p: rewiring probability must be a finite number in [0, 1], "
                                        f"got {brief(p)}")
        return {"k": int(k), "p": float(p)}
    if name == "scale-free":
        m = params.get("m", min(2, n - 1))
        if not _is_int(m) or not 1 <= m < n:
            raise InvalidParameterError(f"m: scale-free attachment must be an int in [1, {n - 1}], "
                                        f"got {brief(m)}")
        return {"m": int(m)}
    return {}


def _family_edges(name: str, size: int, params: dict[str, Any]) -> float:
    """Upper estimate of the number of edges of family ``name`` on ``n`` nodes (no allocation)."""
    n = limits.as_float(size)  # (an n beyond float64: inf, refused by the memory check)
    if name == "complete":
        return n * (n - 1) / 2
    p, k, m = params.get("p"), params.get("k"), params.get("m")
    if name == "erdos-renyi":  # (a p outside [0, 1], NaN included, is named by _family_params)
        q = float(p) if _is_real(p) and 0.0 <= p <= 1.0 else min(1.0, 2.0 * math.log(n) / n)
        return q * n * (n - 1) / 2 + 6 * math.sqrt(n * n / 2 + 1.0)
    if name == "small-world":
        return n * (min(max(int(k), 0), n) if _is_int(k) else min(4, n - 1)) / 2
    if name == "scale-free":
        return n * (min(max(int(m), 0), n) if _is_int(m) else min(2, n - 1))
    return 2.0 * n  # line, ring, star, grid: at most 2 n


def _family(name: str, n: int, rng: np.random.Generator, params: dict[str, Any]) -> nx.Graph:
    if name == "line":
        return nx.path_graph(n)
    if name == "ring":
        return nx.cycle_graph(n)
    if name == "star":
        return nx.star_graph(n - 1)
    if name == "complete":
        return nx.complete_graph(n)
    if name == "grid":
        rows = params["rows"]
        return nx.convert_node_labels_to_integers(nx.grid_2d_graph(rows, n // rows))
    seed = int(rng.integers(2**31))
    if name == "erdos-renyi":
        return nx.gnp_random_graph(n, params["p"], seed=seed)
    if name == "small-world":
        return nx.watts_strogatz_graph(n, params["k"], params["p"], seed=seed)
    return nx.barabasi_albert_graph(n, params["m"], seed=seed)


def _is_real(v: Any) -> TypeGuard[float | np.integer[Any] | np.floating[Any]]:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def check_seed(seed: Any, name: str = "seed") -> None:
    """Raise :class:`InvalidParameterError` unless ``seed`` is ``None``, an int ``>= 0`` (numpy
    integers too) or a ``numpy.random`` Generator, BitGenerator or SeedSequence."""
    if isinstance(seed, (np.random.Generator, np.random.BitGenerator, np.random.SeedSequence)):
        return
    checks.check_seed(seed, name, also=", a numpy Generator, BitGenerator or SeedSequence")


def make_graph(spec: GraphLike, n: int | None = None, *, seed: Any = 0, **params: Any) -> Graph:
    """Build and validate a :class:`Graph`.

    Args:
        spec: a family name from :data:`GRAPH_FAMILIES`, a :class:`Graph`, a ``networkx.Graph``
            or ``MultiGraph`` with nodes ``0..n-1`` (weighted or not), an edge list
            ``[(i, j), ...]``, or a symmetric adjacency matrix of shape ``(n, n)`` (0/1, or
            non-negative edge weights). What each means: the module docstring.
        n: number of nodes; required for a family name, optional for an edge list (default:
            one more than the largest label), ignored otherwise.
        seed: seed of the random families (None, an int >= 0, or a numpy Generator); they are
            resampled until connected.
        **params: family parameters (:data:`FAMILY_PARAMS`; numpy numbers are accepted):
            ``rows`` (grid), ``p`` (erdos-renyi, small-world), ``k`` (small-world, default
            ``min(4, n-1)``), ``m`` (scale-free, default ``min(2, n-1)``).

    Raises:
        GraphError: the graph is disconnected, has a self-loop, is asymmetric or directed, has
            fewer than 2 nodes, badly labelled nodes or bad edge weights.
        InvalidParameterError: a bad family parameter, ``n`` or ``seed``.
        MemoryLimitError: the graph would not fit in memory (:mod:`consensus_env.limits`).
    """
    if isinstance(spec, Graph):
        reject_unknown(params, (), "make_graph(Graph)")
        return spec
    if isinstance(spec, str):
        if spec not in GRAPH_FAMILIES:
            raise InvalidParameterError(f"graph: unknown family {brief(spec)}; known: {list(GRAPH_FAMILIES)}")
        reject_unknown(params, FAMILY_PARAMS.get(spec, {}), f"graph family {spec!r}")
        if n is None or not _is_int(n):
            raise InvalidParameterError(f"n_agents: an int >= 2 is required for family {spec!r}, "
                                        f"got {brief(n)}")
        if n < 2:
            raise GraphError(f"graph: needs at least 2 nodes, got n_agents={n}")
        check_seed(seed)
        n = int(n)
        limits.check_memory(limits.graph_bytes(n, _family_edges(spec, n, params), networkx=True),
                            param="n_agents", what=f"a {spec!r} graph on {brief(n)} agents")
        prm = _family_params(spec, n, params)
        rng = np.random.default_rng(seed)
        for _ in range(_MAX_RESAMPLES if spec in _RANDOM_FAMILIES else 1):
            g = _family(spec, n, rng, prm)
            if nx.is_connected(g):
                return _from_networkx(g, name=spec)
        raise GraphError(
            f"graph: family {brief(spec)} with n={n} and {params} gave no connected graph in "
            f"{_MAX_RESAMPLES} draws; raise the edge density"
        )
    reject_unknown(params, (), "make_graph")
    if isinstance(spec, nx.Graph):
        return _from_networkx(spec)
    try:
        arr = np.asarray(spec)
    except ValueError:  # ragged nested sequences
        raise GraphError("graph: an edge list must be pairs (i, j) of node labels") from None
    if arr.size == 0 and arr.ndim <= 2 and (arr.ndim < 2 or arr.shape[-1] in (0, 2)):
        return _edge_list(arr.reshape(0, 2).astype(np.int64), n)  # no edges at all
    if arr.ndim == 2 and arr.shape[0] == arr.shape[1] and arr.shape[0] != 2 and arr.shape[1] != 2:
        return _from_adjacency(arr)
    if arr.ndim == 2 and arr.shape[1] == 2 and arr.shape[0] != 2:
        return _edge_list(arr, n)
    if arr.ndim == 2 and arr.shape == (2, 2):
        # A 2x2 array is ambiguous. A 0/1 one with zero diagonal is read as an adjacency: as an
        # edge list it is either the same graph ([[0, 1], [1, 0]]) or has a self-loop.
        if (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool) and np.isin(arr, (0, 1)).all() \
                and not arr.diagonal().any():
            return _from_adjacency(arr)
        return _edge_list(arr, n)
    if arr.ndim == 2:
        raise GraphError(f"graph: an adjacency matrix must be square (n, n), got shape {arr.shape}")
    raise GraphError(
        "graph: expected a family name, Graph, networkx.Graph, edge list of shape (m, 2) or "
        f"(n, n) adjacency; got {type(spec).__name__} of shape {arr.shape}"
    )


def _edge_list(arr: NDArray[Any], n: int | None) -> Graph:
    if n is not None and not _is_int(n):
        raise GraphError(f"graph: n must be an int, got {brief(n)}")
    real = np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    if arr.dtype == bool or not real:
        raise GraphError(f"graph: edge-list node labels must be integers 0..n-1, got dtype {arr.dtype} "
                         f"(e.g. {arr.ravel()[:2].tolist()})")
    if not np.issubdtype(arr.dtype, np.integer):
        if not _whole_labels(arr):
            raise GraphError("graph: edge-list node labels must be integers 0..n-1 (given as floats: "
                             f"whole numbers up to {_MAX_FLOAT_LABEL:.0f})")
        arr = arr.astype(np.int64)
    elif arr.size and (arr.min() < np.iinfo(np.int64).min or arr.max() > np.iinfo(np.int64).max):
        raise GraphError("graph: edge-list node labels must be integers 0..n-1 that fit int64")
    if n is None:
        n = int(arr.max()) + 1 if arr.size else 0
    return Graph(int(n), arr)
