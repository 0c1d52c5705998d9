"""Scenarios: the registry, the paper's cases as in Remark 1, overrides and their validation."""

from __future__ import annotations

import dataclasses

import networkx as nx
import numpy as np
import pytest
from conftest import PAPER, PAPER_X0

from consensus_env.errors import InvalidParameterError, UnknownParameterError
from consensus_env.graphs import make_graph
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario


def test_list_scenarios() -> None:
    assert list_scenarios() == ["paper-a", "paper-b", "paper-c", "paper-d", "constant", "time-varying",
                                "antagonistic"]
    for name in list_scenarios():
        sc = make_scenario(name)
        assert isinstance(sc, Scenario) and sc.name == name


@pytest.mark.parametrize("case", ["a", "b", "c", "d"])
def test_paper_scenarios_exactly_as_remark_1(case: str) -> None:
    sc = make_scenario(f"paper-{case}")
    alpha, (b12, b21, b23, b32) = PAPER[case]
    g = sc.graph
    assert g.n == 3 and nx.is_isomorphic(g.to_networkx(), nx.path_graph(3))
    assert sorted(map(tuple, g.edges.tolist())) == [(0, 1), (1, 2)]
    assert sc.alpha == alpha
    # beta[k] couples agent row[k] to neighbour col[k]: look each paper entry up by its edge
    by_edge = {(int(i), int(j)): b for i, j, b in zip(g.row, g.col, sc.beta, strict=True)}  # type: ignore[arg-type]
    assert by_edge == {(0, 1): b12, (1, 0): b21, (1, 2): b23, (2, 1): b32}
    assert sc.x0 == tuple(PAPER_X0)
    assert sc.deterministic and not sc.time_varying
    assert sc.u_max == 10.0 and sc.divergence_bound == 1e6
    x0a, ca = sc.sample(np.random.default_rng(0))
    x0b, cb = sc.sample(np.random.default_rng(1))
    np.testing.assert_array_equal(x0a, PAPER_X0)
    np.testing.assert_array_equal(x0a, x0b)
    np.testing.assert_array_equal(ca.alpha_bar, alpha)
    np.testing.assert_array_equal(ca.beta_bar, cb.beta_bar)
    np.testing.assert_array_equal(ca.beta_bar, sc.beta)


def test_family_defaults() -> None:
    c = make_scenario("constant")
    assert c.graph.n == 10 and c.variation == "constant" and c.antagonistic_fraction == 0.0
    tv = make_scenario("time-varying")
    assert tv.variation == "sinusoidal" and tv.time_varying and tv.amplitude == 0.2 and tv.frequency == 1.0
    ant = make_scenario("antagonistic")
    assert ant.antagonistic_fraction == 0.3
    for sc in (c, tv, ant):
        assert not sc.deterministic
        assert sc.u_max == 10.0
        np.testing.assert_array_equal(sc.xi_array(), np.ones(sc.graph.m))


def test_sampling_reproducible_and_in_range() -> None:
    sc = make_scenario("time-varying", x0_range=(-1.0, 2.0), n_agents=15)
    x0, c = sc.sample(np.random.default_rng(4))
    x0b, cb = sc.sample(np.random.default_rng(4))
    x0c, cc = sc.sample(np.random.default_rng(5))
    np.testing.assert_array_equal(x0, x0b)
    np.testing.assert_array_equal(c.phase_beta, cb.phase_beta)
    assert not np.array_equal(x0, x0c) and not np.array_equal(c.alpha_bar, cc.alpha_bar)
    assert np.all((x0 >= -1.0) & (x0 <= 2.0)) and x0.shape == (15,)
    assert c.omega.shape == (1,)


def test_overrides() -> None:
    sc = make_scenario("constant", graph="star", n_agents=7, variation="smooth-random", amplitude=0.3,
                       frequency=2.5, u_max=3.0, divergence_bound=1e4, alpha_range=(0.9, 1.1),
                       beta_range=(0.2, 0.4), antagonistic_fraction=0.5, x0_range=(-2.0, 2.0))
    assert sc.graph.n == 7 and sc.graph.name == "star" and sc.graph.max_degree == 6
    assert (sc.variation, sc.amplitude, sc.frequency, sc.u_max) == ("smooth-random", 0.3, 2.5, 3.0)
    assert (sc.divergence_bound, sc.alpha_range, sc.beta_range) == (1e4, (0.9, 1.1), (0.2, 0.4))
    assert sc.antagonistic_fraction == 0.5 and sc.x0_range == (-2.0, 2.0)
    assert sc.name == "constant"
    # n_agents alone keeps the family
    assert make_scenario("constant", n_agents=13).graph == make_graph("ring", 13)
    # explicit x0, xi
    ring5 = make_scenario("constant", n_agents=5, x0=[1, 2, 3, 4, 5], xi=[1, 2, 3, 4, 5])
    assert ring5.x0 == (1.0, 2.0, 3.0, 4.0, 5.0)
    np.testing.assert_array_equal(ring5.xi_array(), [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(ring5.sample(np.random.default_rng(0))[0], [1, 2, 3, 4, 5])
    # graph as networkx / edge list / adjacency
    assert make_scenario("constant", graph=nx.petersen_graph()).graph.n == 10
    assert make_scenario("constant", graph=[(0, 1), (1, 2), (2, 0)]).graph == make_graph("ring", 3)
    assert make_scenario("constant", graph=np.ones((4, 4)) - np.eye(4)).graph == make_graph("complete", 4)
    assert make_scenario("constant", graph="erdos-renyi", n_agents=12, graph_params={"p": 0.5}).graph.n == 12
    # paper case with time variation around the paper's values, and with new values
    tv = make_scenario("paper-b", variation="sinusoidal", amplitude=0.1)
    assert tv.time_varying and tv.alpha == PAPER["b"][0]
    new = make_scenario("paper-a", x0=(1.0, 0.0, 0.0), beta=(1.0, 0.5, 0.5, 1.0))
    assert new.x0 == (1.0, 0.0, 0.0) and new.beta == (1.0, 0.5, 0.5, 1.0) and new.alpha == PAPER["a"][0]
    # a paper case on a new graph must say what it draws instead
    big = make_scenario("paper-a", n_agents=6, alpha=None, beta=None, x0=None)
    assert big.graph == make_graph("line", 6) and big.alpha is None
    # replace() validates the same way
    assert make_scenario("paper-a").replace(u_max=2.0).u_max == 2.0
    with pytest.raises(InvalidParameterError, match="u_max"):
        make_scenario("paper-a").replace(u_max=-2.0)


def test_zero_amplitude_time_varying_is_constant() -> None:
    sc = make_scenario("time-varying", amplitude=0.0)
    assert not sc.time_varying
    _, c = sc.sample(np.random.default_rng(0))
    assert c.omega.shape == (0,)


def test_graph_seed_fixes_random_family_graphs() -> None:
    kw = {"graph": "erdos-renyi", "n_agents": 14}
    a = make_scenario("constant", graph_seed=3, **kw)
    assert a.graph == make_scenario("constant", graph_seed=3, **kw).graph
    assert a.graph == make_graph("erdos-renyi", 14, seed=3)
    assert a.graph_seed == 3
    assert len({make_scenario("constant", graph_seed=s, **kw).graph.edges.tobytes() for s in range(6)}) > 1
    assert make_scenario("constant", **kw).graph == make_graph("erdos-renyi", 14, seed=0)  # default 0
    # resets draw coefficients, never a new graph
    before = a.graph.edges.copy()
    a.sample(np.random.default_rng(1))
    np.testing.assert_array_equal(a.graph.edges, before)
    # graph_seed alone re-draws the scenario's own family
    sw = make_scenario("constant", graph="small-world", n_agents=12)
    assert sw.replace(graph_seed=9).graph == make_graph("small-world", 12, seed=9)


def test_scenario_is_frozen_and_hashable() -> None:
    sc = make_scenario("paper-a")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.u_max = 3.0  # type: ignore[misc]
    assert sc == make_scenario("paper-a") and hash(sc) == hash(make_scenario("paper-a"))
    assert sc != make_scenario("paper-b")


def test_unknown_keyword_is_type_error_naming_it() -> None:
    with pytest.raises(UnknownParameterError, match="'horizon'") as info:
        make_scenario("paper-a", horizon=10.0)
    assert isinstance(info.value, TypeError)
    with pytest.raises(TypeError, match="'n_agent'"):
        make_scenario("constant", n_agent=5)
    with pytest.raises(TypeError, match="'name'"):
        make_scenario("constant", **{"name": "x"})
    with pytest.raises(TypeError, match="'foo'"):
        make_scenario("constant").replace(foo=1)


def test_unknown_scenario_lists_known() -> None:
    with pytest.raises(InvalidParameterError, match="paper-e") as info:
        make_scenario("paper-e")
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    for name in list_scenarios():
        assert name in msg
    with pytest.raises(InvalidParameterError, match="paper-a"):
        make_scenario(3)  # type: ignore[arg-type]


BAD_VALUES = [
    ({"variation": "square"}, r"variation.*'constant', 'sinusoidal', 'smooth-random'"),
    ({"amplitude": -0.1}, r"amplitude.*>= 0"),
    ({"amplitude": "big"}, r"amplitude.*number"),
    ({"frequency": 0.0}, r"frequency.*> 0"),
    ({"frequency": float("inf")}, r"frequency"),
    ({"u_max": -1.0}, r"u_max.*> 0"),
    ({"u_max": True}, r"u_max.*number"),
    ({"divergence_bound": 0}, r"divergence_bound.*> 0"),
    ({"antagonistic_fraction": 1.5}, r"antagonistic_fraction.*<= 1"),
    ({"antagonistic_fraction": -0.1}, r"antagonistic_fraction.*>= 0"),
    ({"alpha_range": (2.0, 1.0)}, r"alpha_range.*low <= high"),
    ({"beta_range": 1.0}, r"beta_range.*pair"),
    ({"x0_range": (0.0, float("nan"))}, r"x0_range.*finite"),
    ({"x0": (1.0, 2.0)}, r"x0.*10 finite numbers.*one per agent"),
    ({"x0": ("a",) * 10}, r"x0.*finite numbers"),
    ({"x0": [np.nan] * 10}, r"x0.*finite"),
    ({"alpha": [1.0] * 9}, r"alpha.*10.*one per agent"),
    ({"beta": [1.0] * 10}, r"beta.*20.*one per directed edge"),
    ({"xi": [1.0] * 9}, r"xi.*10.*one per undirected edge"),
    ({"xi": [1.0] * 9 + [-1.0]}, r"xi.*> 0"),
    ({"graph_seed": -1}, r"graph_seed.*>= 0"),
    ({"graph_seed": 1.5}, r"graph_seed.*int"),
    ({"n_agents": "ten"}, r"n_agents.*int"),
    ({"n_agents": 1}, r"at least 2"),
    ({"n_agents": 2}, r"n_agents.*ring.*at least 3"),
    ({"graph": "hypercube"}, r"graph.*unknown family.*known"),
    ({"graph": make_graph("line", 5), "n_agents": 8}, r"n_agents.*8.*5"),
    ({"graph": nx.path_graph(4), "n_agents": 5}, r"n_agents"),
    ({"graph": [(0, 1), (2, 3)]}, r"disconnected"),
    ({"graph_params": [("p", 0.5)]}, r"graph_params.*dict"),
    ({"graph": "erdos-renyi", "graph_params": {"p": 2.0}}, r"p:.*\(0, 1\]"),
]


@pytest.mark.parametrize(("overrides", "match"), BAD_VALUES)
def test_bad_values_name_the_parameter(overrides: dict, match: str) -> None:
    with pytest.raises(InvalidParameterError, match=match) as info:
        make_scenario("constant", **overrides)
    assert isinstance(info.value, ValueError)


def test_paper_case_fixed_values_on_a_new_graph_are_refused() -> None:
    with pytest.raises(InvalidParameterError, match=r"alpha.*pass alpha="):
        make_scenario("paper-a", n_agents=5)
    with pytest.raises(InvalidParameterError, match="x0"):
        make_scenario("paper-a", graph="ring", alpha=None, beta=None)
    with pytest.raises(InvalidParameterError, match=r"n_agents.*custom"):
        make_scenario("constant", graph=nx.petersen_graph()).replace(n_agents=12)


# ---------------------------------------------------------------------------- weighted graphs give xi
def weighted_ring(n: int, weights: list[float]) -> nx.Graph:
    g = nx.cycle_graph(n)
    for (i, j), w in zip(sorted((min(e), max(e)) for e in g.edges), weights, strict=True):
        g[i][j]["weight"] = w
    return g


def test_weighted_graph_weights_are_the_reference_weights() -> None:
    import scipy.linalg

    import consensus_env as ce

    w = [0.5, 2.0, 1.0, 3.0, 0.25]
    g = weighted_ring(5, w)
    sc = make_scenario("constant", graph=g)
    assert sc.xi is None and sc.graph.weighted
    np.testing.assert_array_equal(sc.xi_array(), w)  # sorted-edge order: (0,1), (0,4), (1,2), (2,3), (3,4)
    # the reference model r' = -L_xi r runs on them: against scipy's expm of networkx's Laplacian
    env = ce.parallel_env(sc, obs_dtype=np.float64, max_cycles=10)
    env.reset(seed=1)
    x0 = env.state()[5:].copy()
    for _ in range(10):
        env.step({a: np.zeros(1, np.float32) for a in env.agents})
    lap = nx.laplacian_matrix(g, nodelist=range(5), weight="weight").toarray()
    np.testing.assert_allclose(env.state()[5:], scipy.linalg.expm(-lap * 0.1) @ x0, rtol=1e-9, atol=1e-12)
    # an explicit xi wins over the graph's weights
    assert make_scenario("constant", graph=g, xi=[1.0] * 5).xi_array().tolist() == [1.0] * 5
    # a new weighted graph of the same topology brings its own weights (nothing is inherited)
    w2 = [1.0, 1.0, 4.0, 1.0, 1.0]
    assert sc.replace(graph=weighted_ring(5, w2)).xi_array().tolist() == w2
    # the paper's scenarios keep their coefficients on a weighted line (same topology)
    line = nx.path_graph(3)
    line[0][1]["weight"], line[1][2]["weight"] = 2.0, 0.5
    pa = make_scenario("paper-a", graph=line)
    assert pa.alpha == make_scenario("paper-a").alpha and pa.xi_array().tolist() == [2.0, 0.5]


def test_weighted_graph_in_a_link_schedule_is_refused() -> None:
    g = weighted_ring(4, [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(InvalidParameterError, match=r"link_schedule: graph 0 carries edge weights"):
        make_scenario("constant", n_agents=4, link_model="schedule", link_schedule=[g])


# ---------------------------------------------------------------------------- magnitudes: products finite
F = float(np.finfo(np.float64).max)


def plant_rate(sc: Scenario) -> float:
    """The bound the docs state, computed independently: (a + d b)(1 + A) D + u_max, in exact
    rational arithmetic (no float overflow), for comparison with float64's largest value."""
    from fractions import Fraction

    d = int(sc.graph.degrees.max())
    a = max(abs(Fraction(v)) for v in sc.alpha) if sc.alpha is not None else \
        d * max(abs(Fraction(v)) for v in sc.alpha_range)
    b = max(abs(Fraction(v)) for v in (sc.beta if sc.beta is not None else sc.beta_range))
    gain = 1 + Fraction(sc.amplitude) if sc.time_varying else Fraction(1)
    rate = (a + d * b) * gain * Fraction(sc.divergence_bound) + Fraction(sc.u_max)
    return float(min(rate, Fraction(F) * 2))


@pytest.mark.parametrize(("overrides", "words"), [
    ({"alpha_range": (-1e308, 1e308)}, ("alpha_range:", "high - low", "overflows float64")),
    ({"x0_range": (-1e308, 1e308), "divergence_bound": 1e308}, ("x0_range:", "overflows")),
    ({"divergence_bound": 1e308}, ("divergence_bound:", "<= 8.99e+307", "+-2 divergence_bound")),
    ({"alpha_range": (1e300, 1e302)}, ("alpha_range, beta_range, divergence_bound, u_max:", "overflows")),
    ({"beta_range": (0.0, 1e303)}, ("beta_range", "(max|alpha| + d max|beta|)")),
    ({"amplitude": 1e303, "variation": "sinusoidal"}, ("amplitude", "overflows float64")),
    ({"u_max": 1.7e308, "divergence_bound": 1e307}, ("u_max", "overflows float64")),
    ({"xi": [1e308] * 10}, ("xi, x0_range:", "reference model's largest rate")),
    ({"frequency": 1e200}, ("frequency:", "<= 1e+150")),
    ({"link_mean_up": 1e308, "link_mean_down": 1e308}, ("link_mean_up, link_mean_down:", "sum")),
    ({"u_max": 10**400}, ("u_max:", "> 0")),
    ({"variation": np.array(["constant", "sinusoidal"])}, ("variation:", "must be one of")),
    ({"link_model": ["bernoulli"]}, ("link_model:", "must be one of")),
])
def test_magnitudes_whose_products_overflow_are_refused(overrides: dict, words: tuple[str, ...]) -> None:
    with pytest.raises(InvalidParameterError) as info:
        make_scenario("constant", **overrides)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


@pytest.mark.parametrize("overrides", [
    {"u_max": 1e308},  # the rate is still finite with the default bound
    {"u_max": 1e303, "divergence_bound": 1e300},
    {"alpha_range": (-1e150, 1e150), "divergence_bound": 1e150},
    {"amplitude": 1e100, "variation": "smooth-random", "frequency": 1e150},
    {"divergence_bound": 8e307, "alpha_range": (0.0, 0.0), "beta_range": (0.0, 0.0)},
])
def test_large_but_finite_products_are_accepted(overrides: dict) -> None:
    sc = make_scenario("time-varying" if "amplitude" in overrides else "constant", **overrides)
    assert plant_rate(sc) <= F


@pytest.mark.parametrize("scale", [1e100, 1e150, 1e200, 3e300, 1e307])
def test_the_plant_rate_limit_is_exactly_float64s_largest_value(scale: float) -> None:
    """Accepted iff the exact (rational) rate bound is <= float64's largest value."""
    ov = {"alpha_range": (0.5 * scale, scale), "beta_range": (0.0, scale), "divergence_bound": 1e6}
    from fractions import Fraction

    d = 2  # the default 10-agent ring
    exact = (d * Fraction(scale) + d * Fraction(scale)) * Fraction(1e6) + Fraction(10.0)
    if exact <= Fraction(F):
        make_scenario("constant", **ov)
    else:
        with pytest.raises(InvalidParameterError, match="overflows float64"):
            make_scenario("constant", **ov)


def test_a_scenario_made_directly_is_validated_too() -> None:
    g = make_graph("ring", 5)
    with pytest.raises(InvalidParameterError, match="alpha_range: the width"):
        Scenario(name="mine", graph=g, alpha_range=(-1e308, 1e308))
    with pytest.raises(InvalidParameterError, match="graph: a Scenario needs a consensus_env Graph"):
        Scenario(name="mine", graph=[(0, 1), (1, 2)])  # type: ignore[arg-type]
    with pytest.raises(InvalidParameterError, match="x0: must be 5 finite numbers"):
        Scenario(name="mine", graph=g, x0=(1.0, 2.0))
    sc = Scenario(name="mine", graph=g, u_max=np.float32(2.0), delay_steps=np.int64(1))  # numpy numbers
    assert type(sc.u_max) is float and type(sc.delay_steps) is int
    assert dataclasses.replace(sc, name="other").u_max == 2.0
