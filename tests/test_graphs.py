"""Graphs: families, inputs, CSR bookkeeping, spectra (vs networkx) and every validation error."""

from __future__ import annotations

from typing import Any

import networkx as nx
import numpy as np
import pytest
from conftest import directed_edges
from hypothesis import given
from hypothesis import strategies as st

from consensus_env.errors import GraphError, InvalidParameterError, UnknownParameterError
from consensus_env.graphs import GRAPH_FAMILIES, Graph, make_graph

FAMILY_CASES = [
    ("line", 7, {}), ("ring", 7, {}), ("star", 7, {}), ("complete", 6, {}),
    ("grid", 12, {}), ("grid", 12, {"rows": 2}), ("erdos-renyi", 20, {}), ("erdos-renyi", 15, {"p": 0.3}),
    ("small-world", 20, {}), ("small-world", 12, {"k": 2, "p": 0.5}), ("scale-free", 20, {}),
    ("scale-free", 10, {"m": 1}),
]


def nx_laplacian(g: nx.Graph) -> np.ndarray:
    return nx.laplacian_matrix(g, nodelist=range(g.number_of_nodes())).toarray().astype(float)


def check_against_networkx(graph: Graph, g: nx.Graph) -> None:
    """Every derived quantity of ``graph`` against networkx's computation on ``g``."""
    n = g.number_of_nodes()
    assert graph.n == n
    assert graph.m == g.number_of_edges()
    assert graph.num_directed_edges == 2 * g.number_of_edges()
    np.testing.assert_array_equal(graph.degrees, [g.degree[i] for i in range(n)])
    assert graph.max_degree == max(d for _, d in g.degree)
    np.testing.assert_array_equal(graph.laplacian(), nx_laplacian(g))
    np.testing.assert_array_equal(graph.adjacency(), nx.to_numpy_array(g, nodelist=range(n)))
    lam = np.sort(np.linalg.eigvalsh(nx_laplacian(g)))
    assert graph.lambda2 == pytest.approx(lam[1], rel=1e-10, abs=1e-12)
    assert graph.lambda2 > 1e-9  # connected
    # directed-edge (CSR) order, built independently from networkx
    dirs = directed_edges(g)
    np.testing.assert_array_equal(np.stack([graph.row, graph.col], axis=1), dirs)
    for i in range(n):
        nbrs = sorted(g.neighbors(i))
        np.testing.assert_array_equal(graph.neighbors(i), nbrs)
        np.testing.assert_array_equal(graph.col[graph.indptr[i]:graph.indptr[i + 1]], nbrs)
        table = graph.neighbor_table[i]
        np.testing.assert_array_equal(table[: len(nbrs)], nbrs)
        assert np.all(table[len(nbrs):] == -1)
    for k, (i, j) in enumerate(dirs):
        assert dirs[graph.reverse_edge[k]] == (j, i)
        assert tuple(graph.edges[graph.undirected_index[k]]) == (min(i, j), max(i, j))
        assert graph.neighbor_table[i, graph.slot[k]] == j
    assert np.all(graph.edges[:, 0] < graph.edges[:, 1])


@pytest.mark.parametrize(("family", "n", "params"), FAMILY_CASES)
def test_family_matches_networkx(family: str, n: int, params: dict) -> None:
    graph = make_graph(family, n, seed=3, **params)
    g = graph.to_networkx()
    assert nx.is_connected(g)
    assert graph.name == family
    check_against_networkx(graph, g)


def test_every_family_is_covered() -> None:
    assert set(GRAPH_FAMILIES) == {f for f, _, _ in FAMILY_CASES}


def test_deterministic_family_structures() -> None:
    n = 6
    assert nx.is_isomorphic(make_graph("line", n).to_networkx(), nx.path_graph(n))
    assert nx.is_isomorphic(make_graph("ring", n).to_networkx(), nx.cycle_graph(n))
    assert nx.is_isomorphic(make_graph("star", n).to_networkx(), nx.star_graph(n - 1))
    assert make_graph("complete", n).m == n * (n - 1) // 2
    assert nx.is_isomorphic(make_graph("grid", 12, rows=3).to_networkx(), nx.grid_2d_graph(3, 4))
    # closed-form algebraic connectivities
    assert make_graph("line", n).lambda2 == pytest.approx(2 - 2 * np.cos(np.pi / n))
    assert make_graph("ring", n).lambda2 == pytest.approx(2 - 2 * np.cos(2 * np.pi / n))
    assert make_graph("star", n).lambda2 == pytest.approx(1.0)
    assert make_graph("complete", n).lambda2 == pytest.approx(n)


def test_paper_line_edge_order() -> None:
    g = make_graph("line", 3)
    # beta_12, beta_21, beta_23, beta_32 in 0-based labels
    np.testing.assert_array_equal(np.stack([g.row, g.col], axis=1), [(0, 1), (1, 0), (1, 2), (2, 1)])
    np.testing.assert_array_equal(g.indptr, [0, 1, 3, 4])


@pytest.mark.parametrize("family", ["erdos-renyi", "small-world", "scale-free"])
def test_random_families_reproducible_from_seed(family: str) -> None:
    n = 16
    assert make_graph(family, n, seed=7) == make_graph(family, n, seed=7)
    graphs = {make_graph(family, n, seed=s).edges.tobytes() for s in range(6)}
    assert len(graphs) > 1  # the seed matters


def test_erdos_renyi_sparse_is_resampled_until_connected() -> None:
    # p = 0.12 on 20 nodes is usually disconnected; the constructor must still return a connected one
    for seed in range(5):
        assert nx.is_connected(make_graph("erdos-renyi", 20, seed=seed, p=0.12).to_networkx())


@pytest.mark.parametrize("family", ["small-world", "scale-free", "erdos-renyi", "line", "star", "complete"])
def test_small_n_defaults(family: str) -> None:
    for n in (3, 4):
        g = make_graph(family, n, seed=0)
        assert g.n == n and nx.is_connected(g.to_networkx())


# ----------------------------------------------------------------------- other inputs
def test_networkx_input() -> None:
    g = nx.petersen_graph()
    graph = make_graph(g)
    check_against_networkx(graph, g)
    # numpy-integer labels are integers too
    g2 = nx.relabel_nodes(nx.cycle_graph(12), {i: np.int64(i) for i in range(12)})
    assert make_graph(g2) == make_graph("ring", 12)


def test_edge_list_inputs() -> None:
    ref = make_graph("ring", 4)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0)]
    assert make_graph(edges) == ref
    assert make_graph(np.array(edges)) == ref
    assert make_graph(np.array(edges, dtype=float)) == ref
    assert make_graph([(1, 0), (2, 1), (3, 2), (0, 3), (0, 1)]) == ref  # order, direction, duplicates
    # two edges: a (2, 2) array that is not a 0/1 adjacency is an edge list
    two = make_graph([(0, 1), (1, 2)])
    assert two == make_graph("line", 3)
    assert make_graph([(0, 2), (2, 1)]) == Graph(3, np.array([(0, 2), (1, 2)]))
    assert make_graph([(0, 1), (1, 2)], 3) == two


def test_adjacency_inputs() -> None:
    g = nx.gnm_random_graph(9, 20, seed=1)
    assert nx.is_connected(g)
    a = nx.to_numpy_array(g, nodelist=range(9))
    graph = make_graph(a)
    check_against_networkx(graph, g)
    assert make_graph(a.astype(bool)) == graph
    assert make_graph(a.astype(int).tolist()) == graph
    assert make_graph(np.array([[0, 1], [1, 0]])) == make_graph("line", 2)


def test_graph_passthrough_and_equality() -> None:
    g = make_graph("ring", 5)
    assert make_graph(g) is g
    assert g == Graph(5, g.edges) and hash(g) == hash(Graph(5, g.edges))
    assert g != make_graph("line", 5)
    assert isinstance(g.n, int)
    with pytest.raises(ValueError):  # read-only arrays
        g.edges[0, 0] = 3


def test_weighted_adjacency_and_laplacian() -> None:
    graph = make_graph("ring", 5)
    w = np.array([0.5, 1.5, 2.0, 3.0, 0.25])
    g = nx.Graph()
    for (i, j), wk in zip(graph.edges.tolist(), w, strict=True):
        g.add_edge(i, j, weight=wk)
    np.testing.assert_allclose(graph.adjacency(w), nx.to_numpy_array(g, nodelist=range(5)))
    lap = nx.laplacian_matrix(g, nodelist=range(5), weight="weight").toarray()
    np.testing.assert_allclose(graph.laplacian(w), lap)


# ----------------------------------------------------------------------- validation errors
ERROR_CASES = [
    # (spec, n, params, message regex)
    ([(0, 1), (2, 3)], None, {}, r"disconnected"),
    (nx.disjoint_union(nx.path_graph(2), nx.path_graph(3)), None, {}, r"disconnected"),
    (np.array([[0, 1, 0], [1, 0, 0], [0, 0, 0]]), None, {}, r"disconnected"),
    ([(0, 1), (1, 2)], 5, {}, r"disconnected"),
    ([], 3, {}, r"disconnected"),
    ([(0, 1), (1, 1), (1, 2)], None, {}, r"self-loop at node 1"),
    (nx.Graph([(0, 1), (1, 2), (2, 2)]), None, {}, r"self-loop at node 2"),
    (np.array([[1, 1, 0], [1, 0, 1], [0, 1, 0]]), None, {}, r"self-loop at node 0"),
    (np.array([[0, 1, 0], [0, 0, 1], [0, 1, 0]]), None, {}, r"asymmetric"),
    (np.array([[0, 1, 1], [1, 0, 1]] * 2), None, {}, r"square"),
    (np.zeros((3, 5)), None, {}, r"square"),
    (np.array([[0, -2, 0], [-2, 0, 1], [0, 1, 0]]), None, {}, r"0 or 1, or finite edge weights >= 0"),
    (np.array([[0, np.inf, 0], [np.inf, 0, 1], [0, 1, 0]]), None, {}, r"A\[0,1\] = inf"),
    (np.array([["0", "1", "0"], ["1", "0", "1"], ["0", "1", "0"]]), None, {}, r"real numbers"),
    (np.array([[0]]), None, {}, r"at least 2 nodes"),
    (nx.empty_graph(1), None, {}, r"at least 2 nodes"),
    ([], None, {}, r"at least 2 nodes"),
    ("line", 1, {}, r"at least 2 nodes"),
    ("complete", 0, {}, r"at least 2 nodes"),
    (nx.relabel_nodes(nx.path_graph(3), {0: "a", 1: "b", 2: "c"}), None, {}, r"node labels"),
    (nx.relabel_nodes(nx.path_graph(3), {0: 1, 1: 2, 2: 3}), None, {}, r"node labels"),
    (nx.relabel_nodes(nx.path_graph(3), {0: 0.0, 1: 1.0, 2: 2.0}), None, {}, r"node labels"),
    ([(-1, 0), (0, 1)], None, {}, r"node labels"),
    ([(0, 1), (1, 3)], 3, {}, r"node labels"),
    ([(0, 0.5), (0.5, 1)], None, {}, r"node labels"),
    ([("a", "b"), ("b", "c"), ("c", "a")], None, {}, r"node labels"),
    (nx.DiGraph([(0, 1), (1, 0)]), None, {}, r"DiGraph"),
    ("not-a-family", 5, {}, r"unknown family.*known"),
    ("ring", 2, {}, r"n_agents.*at least 3"),
    ("grid", 7, {"rows": 2}, r"rows.*divisor"),
    ("erdos-renyi", 8, {"p": 0.0}, r"p:.*\(0, 1\]"),
    ("erdos-renyi", 8, {"p": "x"}, r"p:"),
    ("small-world", 8, {"k": 8}, r"k:.*\[2, 7\]"),
    ("small-world", 8, {"p": 1.5}, r"p:.*\[0, 1\]"),
    ("scale-free", 8, {"m": 0}, r"m:.*\[1, 7\]"),
    ("line", 2.5, {}, r"n_agents"),
    (3.0, None, {}, r"expected"),
]


@pytest.mark.parametrize(("spec", "n", "params", "match"), ERROR_CASES)
def test_validation_errors(spec: Any, n: Any, params: dict, match: str) -> None:
    with pytest.raises(InvalidParameterError, match=match) as info:
        make_graph(spec, n, **params)
    assert isinstance(info.value, ValueError)


def test_structural_errors_are_graph_errors() -> None:
    assert issubclass(GraphError, ValueError)
    for spec, n, match in [([(0, 1), (2, 3)], None, "disconnected"), ([(0, 0), (0, 1)], None, "self-loop"),
                           (np.array([[0, 1], [0, 0]]), None, "asymmetric"),
                           (np.ones((2, 3)), None, "square"), ([], 1, "at least 2"),
                           (nx.relabel_nodes(nx.path_graph(2), {0: "x", 1: "y"}), None, "labels")]:
        with pytest.raises(GraphError, match=match):
            make_graph(spec, n)
    with pytest.raises(GraphError, match="at least 2"):
        Graph(1, np.zeros((0, 2), dtype=np.int64))
    with pytest.raises(GraphError, match="disconnected"):
        Graph(4, np.array([[0, 1], [2, 3]]))


def test_unknown_family_parameter_is_type_error() -> None:
    with pytest.raises(UnknownParameterError, match="'q'") as info:
        make_graph("erdos-renyi", 8, q=0.3)
    assert isinstance(info.value, TypeError)
    with pytest.raises(UnknownParameterError, match="rows"):
        make_graph("line", 4, rows=2)
    with pytest.raises(UnknownParameterError):
        make_graph([(0, 1)], p=0.5)


# ----------------------------------------------------------------------- property test
@st.composite
def connected_graphs(draw: st.DrawFn) -> nx.Graph:
    n = draw(st.integers(2, 9))
    # a random spanning tree (connected) plus random extra edges
    edges = {(draw(st.integers(0, i - 1)), i) for i in range(1, n)}
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=12))
    edges |= {(min(i, j), max(i, j)) for i, j in extra if i != j}
    perm = draw(st.permutations(range(n)))
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from((perm[i], perm[j]) for i, j in edges)
    return g


@given(connected_graphs())
def test_property_any_connected_graph(g: nx.Graph) -> None:
    check_against_networkx(make_graph(g), g)
    a = nx.to_numpy_array(g, nodelist=range(g.number_of_nodes()))
    if g.number_of_nodes() != 2:
        assert make_graph(a) == make_graph(g)
    assert make_graph(list(g.edges), g.number_of_nodes()) == make_graph(g)


# ----------------------------------------------------------------------- multigraphs, weights, directed input
def topology(g: nx.Graph) -> nx.Graph:
    """The unweighted simple graph of ``g``'s edges (networkx reads ``"weight"`` by default)."""
    h = nx.Graph()
    h.add_nodes_from(range(g.number_of_nodes()))
    h.add_edges_from(g.edges())
    return h


def nx_weighted_laplacian(g: nx.Graph) -> np.ndarray:
    """networkx's weighted Laplacian (parallel edges of a MultiGraph add up; missing weight = 1)."""
    lap = nx.laplacian_matrix(g, nodelist=range(g.number_of_nodes()), weight="weight")
    return lap.toarray().astype(float)


@pytest.mark.parametrize("edges", [
    [(0, 1), (1, 2)],  # a path: the triples (u, v, key) must not be read as pairs
    [(0, 1), (1, 2), (2, 3), (3, 0)],  # a 4-cycle: no false self-loop
])
def test_multigraph_without_parallel_edges_is_the_simple_graph(edges: list[tuple[int, int]]) -> None:
    mg = nx.MultiGraph(edges)
    graph = make_graph(mg)
    simple = nx.Graph(mg)  # networkx's own collapse of the multigraph
    check_against_networkx(graph, simple)
    assert not graph.weighted
    assert make_graph(mg) == make_graph(list(simple.edges))


@pytest.mark.parametrize("edges", [
    [(0, 1), (0, 1), (1, 2)],
    [(0, 1), (0, 1), (1, 2), (2, 1), (1, 2), (2, 0)],  # parallel edges in both orientations
])
def test_unweighted_multigraph_adds_parallel_edges_as_networkx_laplacian(edges: list[tuple[int, int]]
                                                                         ) -> None:
    """Parallel edges add up whether or not weights are given: each unweighted one counts
    networkx's default weight 1, so the Laplacian is networkx's of the multigraph, and the graph
    equals the same multigraph with every weight given as 1 (or one weight given on one edge)."""
    mg = nx.MultiGraph(edges)
    graph = make_graph(mg)
    assert graph.weighted
    np.testing.assert_allclose(graph.laplacian(graph.weights), nx_weighted_laplacian(mg))
    check_against_networkx(graph, topology(mg))
    ones = nx.MultiGraph()
    ones.add_edges_from(edges, weight=1.0)
    assert make_graph(ones) == graph
    one = nx.MultiGraph(edges)
    u, v, key = next(iter(one.edges(keys=True)))
    one.edges[u, v, key]["weight"] = 1.0  # a weight on one edge only: the others count 1 each
    assert make_graph(one) == graph


def test_weighted_multigraph_sums_parallel_weights_as_networkx_laplacian() -> None:
    mg = nx.MultiGraph()
    mg.add_edge(0, 1, weight=0.5)
    mg.add_edge(1, 0, weight=2.0)  # parallel to (0, 1): 2.5 in all
    mg.add_edge(1, 2, weight=3.0)
    mg.add_edge(2, 3)  # no weight: networkx's default 1
    mg.add_edge(3, 0, weight=0.25)
    graph = make_graph(mg)
    assert graph.weighted and graph.m == 4
    np.testing.assert_allclose(graph.laplacian(graph.weights), nx_weighted_laplacian(mg))
    check_against_networkx(graph, topology(mg))


def test_weighted_networkx_graph_carries_its_weights() -> None:
    g = nx.petersen_graph()
    rng = np.random.default_rng(4)
    for i, j in g.edges:
        g[i][j]["weight"] = float(rng.uniform(0.1, 5.0))
    g[0][1]["weight"] = np.float32(2.5)  # numpy numbers are numbers
    del g[2][3]["weight"]  # networkx's default 1
    g[4][3]["colour"] = "red"  # other attributes are ignored
    graph = make_graph(g)
    check_against_networkx(graph, topology(g))
    np.testing.assert_allclose(graph.laplacian(graph.weights), nx_weighted_laplacian(g))
    np.testing.assert_allclose(graph.adjacency(graph.weights),
                               nx.to_numpy_array(g, nodelist=range(10), weight="weight"))
    assert make_graph(graph.to_networkx()) == graph  # weights round-trip
    assert graph != make_graph(nx.petersen_graph()) and graph.same_topology(make_graph(nx.petersen_graph()))
    assert hash(graph) != hash(make_graph(nx.petersen_graph()))


def test_weighted_adjacency_is_a_weighted_graph() -> None:
    a = np.array([[0, 2.0, 0, 0.5], [2.0, 0, 1.0, 0], [0, 1.0, 0, 3.0], [0.5, 0, 3.0, 0]])
    graph = make_graph(a)
    g = nx.from_numpy_array(a)  # networkx reads the entries as weights
    np.testing.assert_allclose(graph.laplacian(graph.weights), nx_weighted_laplacian(g))
    check_against_networkx(graph, topology(g))
    assert not make_graph((a > 0).astype(int)).weighted  # a 0/1 matrix is unweighted


@pytest.mark.parametrize("weight", [0.0, -1.0, float("nan"), float("inf"), "heavy", True, None])
def test_bad_edge_weights_are_refused_naming_the_edge(weight: Any) -> None:
    g = nx.path_graph(3)
    g[0][1]["weight"] = 1.0
    g[1][2]["weight"] = weight
    if weight is None:  # an explicit None is networkx's "no weight": the default 1
        assert make_graph(g).weights.tolist() == [1.0, 1.0]
        return
    with pytest.raises(GraphError, match=r"edge \(1, 2\).*weight") as info:
        make_graph(g)
    assert "> 0" in str(info.value) or "numbers" in str(info.value)


def test_weighted_graph_constructor_aligns_and_validates_weights() -> None:
    g = Graph(3, np.array([[2, 1], [0, 1]]), weights=np.array([3.0, 2.0]))
    np.testing.assert_array_equal(g.edges, [[0, 1], [1, 2]])
    np.testing.assert_array_equal(g.weights, [2.0, 3.0])  # moved with their edges
    with pytest.raises(GraphError, match="once"):
        Graph(3, np.array([[0, 1], [1, 0], [1, 2]]), weights=np.ones(3))
    with pytest.raises(GraphError, match="one number per edge"):
        Graph(3, np.array([[0, 1], [1, 2]]), weights=np.ones(3))


@pytest.mark.parametrize("cls", [nx.DiGraph, nx.MultiDiGraph])
def test_directed_networkx_graphs_are_refused(cls: type) -> None:
    with pytest.raises(GraphError, match=rf"{cls.__name__}.*undirected.*to_undirected"):
        make_graph(cls([(0, 1), (1, 2), (2, 0)]))
    # the documented way: symmetrise explicitly
    assert make_graph(cls([(0, 1), (1, 2)]).to_undirected()) == make_graph("line", 3)


def test_numpy_integers_are_accepted_as_family_parameters() -> None:
    assert make_graph("grid", 4, rows=np.int64(2)) == make_graph("grid", 4, rows=2)
    assert make_graph("small-world", 6, k=np.int64(2), p=np.float32(0.5), seed=np.int64(3)) == \
        make_graph("small-world", 6, k=2, p=0.5, seed=3)
    assert make_graph("scale-free", 8, m=np.int32(1)) == make_graph("scale-free", 8, m=1)
    assert make_graph("ring", np.int64(5)) == make_graph("ring", 5)
    with pytest.raises(InvalidParameterError, match="rows"):
        make_graph("grid", 4, rows=np.float64(2.0))  # an integer parameter stays an integer


@pytest.mark.parametrize("seed", [-1, 1.5, "zero", True, [1, 2]])
def test_bad_seed_is_a_typed_error(seed: Any) -> None:
    with pytest.raises(InvalidParameterError, match=r"seed: must be None or an int >= 0"):
        make_graph("erdos-renyi", 6, seed=seed)
    make_graph("erdos-renyi", 6, seed=np.random.default_rng(1))  # a Generator is a seed


# ----------------------------------------------------------------------- size: cheap checks, then memory
@pytest.mark.parametrize("label", [10**7, 2**40, 2**62])
def test_huge_label_fails_at_once_without_allocating(label: int) -> None:
    import tracemalloc

    tracemalloc.start()
    with pytest.raises(GraphError, match=r"disconnected \(nodes \[2, 3, 4, 5, 6\]\.\.\. are in no edge\)"):
        make_graph([(0, 1), (1, label)])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 10**6  # bytes: nothing of size n was allocated


def test_huge_float_label_is_refused() -> None:
    with pytest.raises(GraphError, match="whole numbers up to"):
        make_graph([(0.0, 1.0), (1.0, 1e300)])


@pytest.mark.parametrize(("family", "n"), [("ring", 3_000_000_000), ("complete", 10**6), ("grid", 10**18)])
def test_family_too_large_for_memory_is_refused(family: str, n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from consensus_env.errors import MemoryLimitError

    monkeypatch.setenv("CONSENSUS_ENV_MEMORY_LIMIT", "4G")
    words = rf"n_agents: a '{family}' graph on {n} agents needs about .* more than the limit of 4.29 GB"
    with pytest.raises(MemoryLimitError, match=words + r" \(CONSENSUS_ENV_MEMORY_LIMIT=4G\)"):
        make_graph(family, n)
    assert issubclass(MemoryLimitError, InvalidParameterError) and issubclass(MemoryLimitError, MemoryError)


def test_connectivity_matches_networkx_on_large_sparse_graphs() -> None:
    g = nx.random_labeled_tree(5000, seed=2)
    check = make_graph(g)
    assert check.m == 4999 and nx.is_connected(check.to_networkx())
    g.remove_edge(*next(iter(g.edges)))
    with pytest.raises(GraphError, match="not reachable from node 0"):
        make_graph(g)
