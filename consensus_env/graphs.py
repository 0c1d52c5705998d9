"""Undirected communication graphs: construction by name or from data, validation, spectra.

A :class:`Graph` stores its ``m`` undirected edges once, as pairs ``(i, j)`` with ``i < j``,
and its ``E = 2 m`` *directed* edges in CSR order: directed edge ``k`` couples agent
``row[k]`` to its neighbour ``col[k]``, sorted by ``(row, col)``. Per-edge arrays of the
dynamics (``beta`` of shape ``(B, E)``) use this order, so for the paper's 3-agent line the
directed edges are ``(0,1), (1,0), (1,2), (2,1)``: the paper's ``beta_12, beta_21, beta_23, beta_32``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import networkx as nx
import numpy as np
from numpy.typing import NDArray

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
_FAMILY_PARAMS: dict[str, tuple[str, ...]] = {
    "grid": ("rows",),
    "erdos-renyi": ("p",),
    "small-world": ("k", "p"),
    "scale-free": ("m",),
}
_MAX_RESAMPLES = 1000

GraphLike = Any  # str | Graph | nx.Graph | edge list | (n, n) adjacency matrix


@dataclass(frozen=True, eq=False)
class Graph:
    """A connected, undirected, simple graph on nodes ``0..n-1``.

    Attributes:
        n: number of nodes (agents), at least 2.
        edges: ``(m, 2)`` int array of undirected edges, each row ``i < j``, sorted.
        name: a label for display (the family name, or ``"custom"``).
    """

    n: int
    edges: NDArray[np.int64]
    name: str = "custom"
    _hash: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        _validate(self.n, edges)
        object.__setattr__(self, "n", int(self.n))
        edges = np.unique(np.sort(edges, axis=1), axis=0)
        edges.setflags(write=False)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "_hash", hash((self.n, edges.tobytes())))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Graph):
            return NotImplemented
        return self.n == other.n and np.array_equal(self.edges, other.edges)

    def __hash__(self) -> int:
        return self._hash

    def __repr__(self) -> str:
        return f"Graph(name={self.name!r}, n={self.n}, m={self.m})"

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
        """Dense ``(n, n)`` adjacency; ``weights`` of shape ``(m,)`` weight the undirected edges."""
        w = np.ones(self.m) if weights is None else np.asarray(weights, dtype=np.float64)
        a = np.zeros((self.n, self.n))
        a[self.edges[:, 0], self.edges[:, 1]] = w
        a[self.edges[:, 1], self.edges[:, 0]] = w
        return a

    def laplacian(self, weights: NDArray[np.floating[Any]] | None = None) -> NDArray[np.float64]:
        """Dense ``(n, n)`` (weighted) Laplacian ``D - A``."""
        a = self.adjacency(weights)
        return np.diag(a.sum(axis=1)) - a

    @cached_property
    def lambda2(self) -> float:
        """Algebraic connectivity: the second-smallest Laplacian eigenvalue (> 0 when connected)."""
        return float(np.linalg.eigvalsh(self.laplacian())[1])

    def to_networkx(self) -> nx.Graph:
        g = nx.Graph()
        g.add_nodes_from(range(self.n))
        g.add_edges_from(map(tuple, self.edges.tolist()))
        return g


def _validate(n: int, edges: NDArray[np.int64]) -> None:
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool):
        raise GraphError(f"graph: n must be an int, got {type(n).__name__}")
    if n < 2:
        raise GraphError(f"graph: needs at least 2 nodes, got n={n}")
    if edges.size and (edges.min() < 0 or edges.max() >= n):
        raise GraphError(f"graph: node labels must be integers 0..{n - 1}, got edge labels "
                         f"from {int(edges.min())} to {int(edges.max())}")
    loops = edges[edges[:, 0] == edges[:, 1]]
    if loops.size:
        raise GraphError(f"graph: self-loop at node {int(loops[0, 0])}; self-loops are not allowed")
    # Connectivity by union-find-free BFS on the edge list.
    adj: list[list[int]] = [[] for _ in range(n)]
    for i, j in edges.tolist():
        adj[i].append(j)
        adj[j].append(i)
    seen = np.zeros(n, dtype=bool)
    stack = [0]
    seen[0] = True
    while stack:
        v = stack.pop()
        for w in adj[v]:
            if not seen[w]:
                seen[w] = True
                stack.append(w)
    if not seen.all():
        missing = np.flatnonzero(~seen)[:5].tolist()
        raise GraphError(
            f"graph: disconnected (nodes {missing}{'...' if (~seen).sum() > 5 else ''} "
            "are not reachable from node 0); the paper requires a connected graph"
        )


def _from_networkx(g: nx.Graph, name: str = "custom") -> Graph:
    if g.is_directed():
        raise GraphError("graph: a networkx DiGraph was given; an undirected nx.Graph is required")
    nodes = list(g.nodes)
    n = len(nodes)
    integral = all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in nodes)
    if not integral or {int(v) for v in nodes} != set(range(n)):
        raise GraphError(
            f"graph: node labels must be the integers 0..{n - 1}; got {nodes[:5]}... "
            "(use networkx.convert_node_labels_to_integers)"
        )
    edges = np.array(list(g.edges), dtype=np.int64).reshape(-1, 2)
    return Graph(n, edges, name=name)


def _from_adjacency(a: NDArray[Any]) -> Graph:
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise GraphError(f"graph: an adjacency matrix must be square (n, n), got shape {a.shape}")
    if not np.isin(a, (0, 1)).all():
        raise GraphError("graph: adjacency entries must be 0 or 1")
    if not np.array_equal(a, a.T):
        i, j = np.argwhere(a != a.T)[0]
        raise GraphError(f"graph: adjacency is asymmetric (A[{i},{j}] != A[{j},{i}]); "
                         "the graph must be undirected")
    if np.any(np.diag(a)):
        i = int(np.flatnonzero(np.diag(a))[0])
        raise GraphError(f"graph: self-loop at node {i} (nonzero diagonal entry)")
    iu, ju = np.nonzero(np.triu(a, 1))
    return Graph(int(a.shape[0]), np.stack([iu, ju], axis=1))


def _family(name: str, n: int, rng: np.random.Generator, params: dict[str, Any]) -> nx.Graph:
    if name == "line":
        return nx.path_graph(n)
    if name == "ring":
        if n < 3:
            raise InvalidParameterError(f"n_agents: a ring needs at least 3 agents, got {n}")
        return nx.cycle_graph(n)
    if name == "star":
        return nx.star_graph(n - 1)
    if name == "complete":
        return nx.complete_graph(n)
    if name == "grid":
        rows = params.get("rows")
        if rows is None:
            rows = max(r for r in range(1, int(np.sqrt(n)) + 1) if n % r == 0)
        if not isinstance(rows, int) or rows < 1 or n % rows:
            raise InvalidParameterError(f"rows: must be a positive divisor of n_agents={n}, got {rows}")
        return nx.convert_node_labels_to_integers(nx.grid_2d_graph(rows, n // rows))
    seed = int(rng.integers(2**31))
    if name == "erdos-renyi":
        p = params.get("p", min(1.0, 2.0 * np.log(n) / n))
        if not _is_real(p) or not 0.0 < p <= 1.0:
            raise InvalidParameterError(f"p: edge probability must be in (0, 1], got {p}")
        return nx.gnp_random_graph(n, p, seed=seed)
    if name == "small-world":
        k = params.get("k", min(4, n - 1))
        p = params.get("p", 0.1)
        if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k < n:
            raise InvalidParameterError(f"k: small-world neighbours must be an int in [2, {n - 1}], got {k}"
                                        + (" (small-world needs n_agents >= 3)" if n < 3 else ""))
        if not _is_real(p) or not 0.0 <= p <= 1.0:
            raise InvalidParameterError(f"p: rewiring probability must be in [0, 1], got {p}")
        return nx.watts_strogatz_graph(n, k, p, seed=seed)
    if name == "scale-free":
        m = params.get("m", min(2, n - 1))
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m < n:
            raise InvalidParameterError(f"m: scale-free attachment must be an int in [1, {n - 1}], got {m}")
        return nx.barabasi_albert_graph(n, m, seed=seed)
    raise InvalidParameterError(f"graph: unknown family {name!r}; known: {list(GRAPH_FAMILIES)}")


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def make_graph(spec: GraphLike, n: int | None = None, *, seed: int | None = 0, **params: Any) -> Graph:
    """Build and validate a :class:`Graph`.

    Args:
        spec: a family name from :data:`GRAPH_FAMILIES`, a :class:`Graph`, a ``networkx.Graph``
            with nodes ``0..n-1``, an edge list ``[(i, j), ...]``, or a symmetric 0/1 adjacency
            matrix of shape ``(n, n)``.
        n: number of nodes; required for a family name, optional for an edge list (default:
            one more than the largest label), ignored otherwise.
        seed: seed of the random families; they are resampled until connected.
        **params: family parameters: ``rows`` (grid), ``p`` (erdos-renyi, small-world),
            ``k`` (small-world, default ``min(4, n-1)``), ``m`` (scale-free, default ``min(2, n-1)``).

    Raises:
        GraphError: the graph is disconnected, has a self-loop, is asymmetric, has fewer than
            2 nodes or badly labelled nodes.
    """
    if isinstance(spec, Graph):
        reject_unknown(params, (), "make_graph(Graph)")
        return spec
    if isinstance(spec, str):
        if spec not in GRAPH_FAMILIES:
            raise InvalidParameterError(f"graph: unknown family {spec!r}; known: {list(GRAPH_FAMILIES)}")
        reject_unknown(params, _FAMILY_PARAMS.get(spec, ()), f"graph family {spec!r}")
        if n is None or isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise InvalidParameterError(f"n_agents: an int >= 2 is required for family {spec!r}, got {n!r}")
        if n < 2:
            raise GraphError(f"graph: needs at least 2 nodes, got n_agents={n}")
        rng = np.random.default_rng(seed)
        for _ in range(_MAX_RESAMPLES if spec in _RANDOM_FAMILIES else 1):
            g = _family(spec, int(n), rng, params)
            if nx.is_connected(g):
                return _from_networkx(g, name=spec)
        raise GraphError(
            f"graph: family {spec!r} with n={n} and {params} gave no connected graph in "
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
    if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer))):
        raise GraphError(f"graph: n must be an int, got {n!r}")
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise GraphError(f"graph: edge-list node labels must be integers 0..n-1, got dtype {arr.dtype} "
                         f"(e.g. {arr.ravel()[:2].tolist()})")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or not np.all(np.mod(arr, 1) == 0):
            raise GraphError("graph: edge-list node labels must be integers 0..n-1")
        arr = arr.astype(np.int64)
    if n is None:
        n = int(arr.max()) + 1 if arr.size else 0
    return Graph(int(n), arr)
