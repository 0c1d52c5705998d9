"""Scenarios: a frozen description of a problem family, and the registry of named ones.

A :class:`Scenario` fixes the graph (drawn once, from ``graph_seed``), the coefficient model
and the initial-state distribution. :meth:`Scenario.sample` draws one instance (coefficients
and ``x0``) from a generator: the only place where per-episode randomness is consumed.

Named scenarios (:func:`list_scenarios`):

=================  ===========================================================================
``paper-a``..``d``  3-agent line, ``x0 = (0.2, 0.4, 1.2)``, alpha/beta of Remark 1 cases (a)-(d)
``constant``        random constant coefficients on a graph family (default: 10-agent ring)
``time-varying``    the same with ``variation="sinusoidal"``, amplitude 0.2, 1 rad/s
``antagonistic``    ``constant`` with 30% of the edges antagonistic (negative beta)
=================  ===========================================================================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np

from consensus_env import limits
from consensus_env.checks import brief, check_choice, is_integer, real_value, real_vector
from consensus_env.coefficients import (
    VARIATIONS,
    CoefficientSample,
    FloatArray,
    num_modes,
    sample_coefficients,
)
from consensus_env.errors import InvalidParameterError, reject_unknown
from consensus_env.graphs import Graph, GraphLike, make_graph
from consensus_env.links import LINK_MODELS, schedule_masks

PAPER_X0 = (0.2, 0.4, 1.2)
# Remark 1 / Figure 1: (alpha_1, alpha_2, alpha_3), (beta_12, beta_21, beta_23, beta_32).
PAPER_CASES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "a": ((1.0, 2.0, 1.0), (1.0, 1.0, 1.0, 1.0)),
    "b": ((1.0, 1.1, 1.0), (1.0, 0.1, 1.0, 1.0)),
    "c": ((1.0, 2.0, 1.0), (-1.0, -1.0, 1.0, 1.0)),
    "d": ((1.0, 1.5, 1.0), (1.0, 1.0, 1.0, 1.0)),
}


@dataclass(frozen=True)
class Scenario:
    """A frozen problem description. Build one with :func:`make_scenario`.

    Every field is validated (and numbers normalised to Python floats and ints) when a
    Scenario is made, however it is made; a bad value raises :class:`InvalidParameterError`
    naming it. Beyond each field's own range, the magnitudes must keep every product the
    dynamics form finite in float64 (see :data:`MAGNITUDE_LIMITS`).

    Attributes:
        name: registry name.
        graph: the plant and reference graph (``n`` agents).
        alpha: fixed nominal ``alpha (n,)``, or ``None`` to draw ``d_i * U(alpha_range)``.
        beta: fixed nominal ``beta (E,)`` in the graph's directed-edge order, or ``None`` to
            draw each direction from ``U(beta_range)``.
        alpha_range, beta_range: ranges of the random draws.
        antagonistic_fraction: probability that an undirected edge has both betas negative.
        variation: ``"constant" | "sinusoidal" | "smooth-random"``.
        amplitude: relative amplitude ``A >= 0`` of the time variation (ignored if constant).
        frequency: angular frequency ``omega > 0`` in rad/s (the band edge for smooth-random).
        xi: reference weights per undirected edge ``(m,)``, or ``None`` for the graph's edge
            weights if it is weighted (:attr:`Graph.weights`: a weighted networkx graph or
            adjacency matrix), else all ones.
        x0: fixed initial state ``(n,)``, or ``None`` to draw ``U(x0_range)`` per agent.
        x0_range: range of the random initial states.
        u_max: actuator limit: an action ``a in [-1, 1]`` applies ``u = u_max * a``.
        divergence_bound: ``|x|`` beyond which an episode ends as diverged.
        graph_seed: seed that drew a random graph family.
        link_model: ``"none" | "bernoulli" | "markov" | "schedule"``, failures of the plant
            graph's links (:mod:`consensus_env.links`; a lost link removes both ``beta_ij`` and
            ``beta_ji`` and both neighbour values from the observations, the reference model
            keeps the designed graph).
        link_drop_prob: ``bernoulli``: probability in ``[0, 1]`` that a link is down in a step.
        link_mean_up, link_mean_down: ``markov``: mean up and down times of a link, in seconds
            (each ``>= dt``).
        link_schedule: ``schedule``: graphs to switch through, each a tuple of undirected edges
            ``(i, j)`` of the designed graph (a subgraph, possibly disconnected).
        link_schedule_period: ``schedule``: seconds each scheduled graph is held.
        obs_noise_std: std of the additive Gaussian noise on received neighbour values
            (:mod:`consensus_env.channels`).
        own_noise_std: std of the Gaussian noise on the agent's measurement of its own state.
        delay_steps: whole steps by which neighbour values arrive late.
        quantisation_step: received neighbour values are rounded to multiples of this (0: off).
    """

    name: str
    graph: Graph
    alpha: tuple[float, ...] | None = None
    beta: tuple[float, ...] | None = None
    alpha_range: tuple[float, float] = (0.5, 1.5)
    beta_range: tuple[float, float] = (0.5, 1.5)
    antagonistic_fraction: float = 0.0
    variation: str = "constant"
    amplitude: float = 0.2
    frequency: float = 1.0
    xi: tuple[float, ...] | None = None
    x0: tuple[float, ...] | None = None
    x0_range: tuple[float, float] = (0.0, 1.0)
    u_max: float = 10.0
    divergence_bound: float = 1e6
    graph_seed: int = 0
    link_model: str = "none"
    link_drop_prob: float = 0.1
    link_mean_up: float = 2.0
    link_mean_down: float = 0.5
    link_schedule: tuple[tuple[tuple[int, int], ...], ...] | None = None
    link_schedule_period: float = 1.0
    obs_noise_std: float = 0.0
    own_noise_std: float = 0.0
    delay_steps: int = 0
    quantisation_step: float = 0.0
    description: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        for key, value in _validated(self).items():
            object.__setattr__(self, key, value)

    @property
    def n_agents(self) -> int:
        return self.graph.n

    @property
    def time_varying(self) -> bool:
        return self.variation != "constant" and self.amplitude != 0.0

    @property
    def imperfect_information(self) -> bool:
        """True when the neighbour information is imperfect in any way (noise, delay, quantisation)."""
        return bool(self.obs_noise_std > 0 or self.own_noise_std > 0 or self.delay_steps > 0
                    or self.quantisation_step > 0)

    @property
    def num_modes(self) -> int:
        """Sinusoidal modes of the coefficient model (0 for constant coefficients)."""
        return num_modes(self.variation) if self.time_varying else 0

    @property
    def deterministic(self) -> bool:
        """True when every reset gives the same instance (nothing is drawn)."""
        return (self.alpha is not None and self.beta is not None and self.x0 is not None
                and self.antagonistic_fraction == 0.0 and not self.time_varying
                and self.link_model in ("none", "schedule") and self.obs_noise_std == 0.0
                and self.own_noise_std == 0.0)

    def xi_array(self) -> FloatArray:
        """Reference weights ``(m,)``: :attr:`xi`, else the graph's weights, else ones."""
        if self.xi is not None:
            return np.asarray(self.xi, dtype=np.float64)
        if self.graph.weights is not None:
            return np.array(self.graph.weights, dtype=np.float64)
        return np.ones(self.graph.m)

    def sample(self, rng: np.random.Generator) -> tuple[FloatArray, CoefficientSample]:
        """Draw one instance: ``x0 (n,)`` and the coefficients, in a fixed order of draws."""
        coeffs = sample_coefficients(
            rng, self.graph,
            alpha=None if self.alpha is None else np.asarray(self.alpha),
            beta=None if self.beta is None else np.asarray(self.beta),
            alpha_range=self.alpha_range, beta_range=self.beta_range,
            antagonistic_fraction=self.antagonistic_fraction,
            variation=self.variation if self.time_varying else "constant",
            frequency=self.frequency,
        )
        if self.x0 is None:
            x0 = rng.uniform(*self.x0_range, size=self.graph.n)
        else:
            x0 = np.asarray(self.x0, dtype=np.float64)
        return x0, coeffs

    def replace(self, **overrides: Any) -> Scenario:
        """A copy with overrides, validated like :func:`make_scenario`."""
        return _build(self, overrides)


# ---------------------------------------------------------------------------- registry
_FAMILY_DEFAULTS: dict[str, dict[str, Any]] = {
    "constant": {"description": "random constant coefficients on a graph family"},
    "time-varying": {"variation": "sinusoidal",
                     "description": "random sinusoidally time-varying coefficients"},
    "antagonistic": {"antagonistic_fraction": 0.3,
                     "description": "random coefficients, 30% of edges antagonistic"},
}
_OVERRIDES = (
    *(f.name for f in dataclasses.fields(Scenario) if f.name not in ("name", "description")),
    "n_agents",
    "graph_params",
)


def list_scenarios() -> list[str]:
    """Names accepted by :func:`make_scenario`."""
    return [f"paper-{c}" for c in PAPER_CASES] + list(_FAMILY_DEFAULTS)


def make_scenario(name: str = "paper-a", **overrides: Any) -> Scenario:
    """Build a named scenario, optionally overriding any field.

    Overrides: every :class:`Scenario` attribute except ``name``, plus ``n_agents`` (for a
    graph family) and ``graph_params`` (a dict of family parameters, e.g. ``{"p": 0.2}``).
    ``graph`` accepts anything :func:`consensus_env.graphs.make_graph` does.

    Raises:
        InvalidParameterError: unknown scenario name or a bad value (the message names it).
        UnknownParameterError: an unknown override.
    """
    if not isinstance(name, str):
        raise InvalidParameterError(f"scenario: name must be a str, one of {list_scenarios()}; "
                                    f"got {brief(name)}")
    reject_unknown(overrides, _OVERRIDES, f"make_scenario({name!r})")
    if name.startswith("paper-") and name[6:] in PAPER_CASES:
        alpha, beta = PAPER_CASES[name[6:]]
        base = Scenario(name=name, graph=make_graph("line", 3), alpha=alpha, beta=beta,
                        x0=PAPER_X0, description=f"Remark 1, case ({name[6:]})")
        return _build(base, overrides)
    if name in _FAMILY_DEFAULTS:
        defaults = dict(_FAMILY_DEFAULTS[name])
        description = defaults.pop("description")
        base = Scenario(name=name, graph=make_graph("ring", 10), description=description, **defaults)
        return _build(base, overrides)
    raise InvalidParameterError(f"scenario: unknown name {brief(name)}; known: {list_scenarios()}")


#: The magnitude limits :class:`Scenario` enforces, as documented in its error messages. With
#: ``D = divergence_bound``, ``d`` the maximum degree, ``A = amplitude`` (0 without time variation),
#: ``a = max |alpha_i|`` (drawn: ``d max |alpha_range|``), ``b = max |beta_ij|``, ``X = max |x0|``:
MAGNITUDE_LIMITS: dict[str, str] = {
    "ranges": "alpha_range, beta_range, x0_range: finite, low <= high, high - low finite",
    "divergence_bound": "0 < D <= 8.99e307 (the guard clips diverged states to +-2 D)",
    "plant rate": "(a + d b)(1 + A) D + u_max finite: the plant's largest |dx/dt| inside the guard",
    "reference rate": "2 max_i sum_j xi_ij X finite: the reference model's largest |dr/dt|",
    "frequency": "0 < frequency <= 1e150 rad/s (omega t finite for episode times up to 1e150 s)",
    "link times": "link_mean_up + link_mean_down finite",
}
FLOAT_MAX = float(np.finfo(np.float64).max)
MAX_DIVERGENCE_BOUND = FLOAT_MAX / 2
MAX_FREQUENCY = 1e150


def _range(name: str, value: Any) -> tuple[float, float]:
    try:
        if isinstance(value, (str, bytes)):  # a string is not a sequence of numbers
            raise TypeError(name)
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError, OverflowError):
        raise InvalidParameterError(f"{name}: must be a pair (low, high) of numbers, got {brief(value)}"
                                    ) from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise InvalidParameterError(f"{name}: must be finite with low <= high, got {brief(value)}")
    if not math.isfinite(hi - lo):
        raise InvalidParameterError(f"{name}: the width high - low = {hi:g} - ({lo:g}) overflows float64; "
                                    f"allowed: a finite width (<= {FLOAT_MAX:.3g}), got {brief(value)}")
    return lo, hi


def _vector(name: str, value: Any, size: int, what: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    arr = real_vector(value)
    if arr is None or arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise InvalidParameterError(f"{name}: must be {size} finite numbers ({what}), got {brief(value)}")
    return tuple(arr.tolist())


def _number(name: str, value: Any, *, positive: bool = False, nonneg: bool = False,
            at_most: float | None = None) -> float:
    v = real_value(value)  # (an int beyond float64: inf)
    if math.isnan(v) and not isinstance(value, (float, np.floating)):
        raise InvalidParameterError(f"{name}: must be a number, got {brief(value)}")
    if not math.isfinite(v) or (positive and v <= 0) or (nonneg and v < 0) or (
            at_most is not None and v > at_most):
        allowed = "> 0" if positive else ">= 0" if nonneg else "finite"
        if at_most is not None:
            allowed += f" and <= {at_most}"
        raise InvalidParameterError(f"{name}: must be {allowed}, got {brief(value)}")
    return v


def _integer(name: str, value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise InvalidParameterError(f"{name}: must be an int >= 0{what}, got {brief(value)}")
    return int(value)


def _validated(sc: Scenario) -> dict[str, Any]:
    """Every field of ``sc`` validated and normalised (the values :class:`Scenario` stores)."""
    if not isinstance(sc.name, str):
        raise InvalidParameterError(f"name: must be a str, got {sc.name!r}")
    if not isinstance(sc.graph, Graph):
        raise InvalidParameterError(f"graph: a Scenario needs a consensus_env Graph, got "
                                    f"{type(sc.graph).__name__} (make_scenario(graph=...) accepts anything "
                                    "make_graph does)")
    g = sc.graph
    n, e, m = g.n, g.num_directed_edges, g.m
    f: dict[str, Any] = {
        "alpha": _vector("alpha", sc.alpha, n, "one per agent"),
        "beta": _vector("beta", sc.beta, e, "one per directed edge"),
        "xi": _vector("xi", sc.xi, m, "one per undirected edge"),
        "x0": _vector("x0", sc.x0, n, "one per agent"),
    }
    if f["xi"] is not None and any(v <= 0 for v in f["xi"]):
        raise InvalidParameterError(f"xi: reference weights must be > 0 (Remark 2), got {f['xi']}")
    for key in ("alpha_range", "beta_range", "x0_range"):
        f[key] = _range(key, getattr(sc, key))
    f["antagonistic_fraction"] = _number("antagonistic_fraction", sc.antagonistic_fraction, nonneg=True,
                                         at_most=1.0)
    f["variation"] = check_choice("variation", sc.variation, VARIATIONS)
    f["amplitude"] = _number("amplitude", sc.amplitude, nonneg=True)
    f["frequency"] = _number("frequency", sc.frequency, positive=True, at_most=MAX_FREQUENCY)
    f["u_max"] = _number("u_max", sc.u_max, positive=True)
    f["divergence_bound"] = _number("divergence_bound", sc.divergence_bound, positive=True)
    f["graph_seed"] = _integer("graph_seed", sc.graph_seed, "")
    f["link_model"] = check_choice("link_model", sc.link_model, LINK_MODELS)
    f["link_drop_prob"] = _number("link_drop_prob", sc.link_drop_prob, nonneg=True, at_most=1.0)
    for key in ("link_mean_up", "link_mean_down", "link_schedule_period"):
        f[key] = _number(key, getattr(sc, key), positive=True)
    for key in ("obs_noise_std", "own_noise_std", "quantisation_step"):
        f[key] = _number(key, getattr(sc, key), nonneg=True)
    f["delay_steps"] = _integer("delay_steps", sc.delay_steps, " (whole steps)")
    schedule = _schedule(sc.link_schedule)
    if schedule is not None:
        schedule_masks(g, schedule)  # every scheduled graph a subgraph of the designed one
    f["link_schedule"] = schedule
    if f["link_model"] == "schedule" and schedule is None:
        raise InvalidParameterError("link_schedule: link_model='schedule' needs link_schedule, a list of "
                                    "graphs (edge lists) on the scenario's nodes")
    _check_x0_within_bound(f["x0"], f["x0_range"], f["divergence_bound"])
    _check_magnitudes(g, f, sc.xi_array() if f["xi"] is None else np.asarray(f["xi"]))
    return f


def _check_magnitudes(g: Graph, f: dict[str, Any], xi: FloatArray) -> None:
    """The products of :data:`MAGNITUDE_LIMITS` (Python floats: an overflow is ``inf``)."""
    bound = f["divergence_bound"]
    if bound > MAX_DIVERGENCE_BOUND:
        raise InvalidParameterError(
            f"divergence_bound: must be <= {MAX_DIVERGENCE_BOUND:.3g} (the divergence guard clips a "
            f"diverged state to +-2 divergence_bound, which must be a finite float64), got {brief(bound)}")
    d = g.max_degree
    tv = f["variation"] != "constant" and f["amplitude"] != 0.0
    names = ["alpha" if f["alpha"] is not None else "alpha_range",
             "beta" if f["beta"] is not None else "beta_range"]
    if f["alpha"] is not None:
        a = max(abs(v) for v in f["alpha"])
    else:
        a = d * max(abs(v) for v in f["alpha_range"])
    b = max(abs(v) for v in f["beta"]) if f["beta"] is not None else max(abs(v) for v in f["beta_range"])
    gain = 1.0 + f["amplitude"] if tv else 1.0
    if tv:
        names.append("amplitude")
    rate = (a + d * b) * gain * bound + f["u_max"]
    if not math.isfinite(rate):
        raise InvalidParameterError(
            f"{', '.join([*names, 'divergence_bound', 'u_max'])}: the plant's largest rate inside the "
            f"divergence guard, (max|alpha| + d max|beta|)(1 + amplitude) divergence_bound + u_max = "
            f"({a:.3g} + {d} * {b:.3g}) * {gain:.3g} * {bound:.3g} + {f['u_max']:.3g}, overflows float64; "
            f"allowed: a finite value (<= {FLOAT_MAX:.3g}): smaller coefficients, amplitude, "
            "divergence_bound or u_max")
    x_name, x_values = ("x0", f["x0"]) if f["x0"] is not None else ("x0_range", f["x0_range"])
    reach = max(abs(v) for v in x_values)
    wdeg = np.zeros(g.n)
    with np.errstate(over="ignore"):  # an overflow to inf is the answer
        np.add.at(wdeg, g.edges[:, 0], xi)
        np.add.at(wdeg, g.edges[:, 1], xi)
    top = float(wdeg.max())
    ref = 2.0 * top * reach
    if not math.isfinite(ref):
        raise InvalidParameterError(
            f"xi, {x_name}: the reference model's largest rate, 2 max_i sum_j xi_ij max|x0| = "
            f"2 * {top:.3g} * {reach:.3g}, overflows float64; allowed: a finite value (<= {FLOAT_MAX:.3g}): "
            "smaller reference weights xi (or graph weights) or initial states")
    if not math.isfinite(f["link_mean_up"] + f["link_mean_down"]):
        raise InvalidParameterError(
            f"link_mean_up, link_mean_down: their sum {f['link_mean_up']:.3g} + {f['link_mean_down']:.3g} "
            f"(the chain's mean cycle) overflows float64; allowed: a finite sum (<= {FLOAT_MAX:.3g})")


def _build(base: Scenario, overrides: dict[str, Any]) -> Scenario:
    reject_unknown(overrides, _OVERRIDES, f"scenario {base.name!r}")
    ov = dict(overrides)
    graph_seed = ov.pop("graph_seed", base.graph_seed)
    if isinstance(graph_seed, bool) or not isinstance(graph_seed, (int, np.integer)) or graph_seed < 0:
        raise InvalidParameterError(f"graph_seed: must be an int >= 0, got {brief(graph_seed)}")
    graph_spec: GraphLike = ov.pop("graph", None)
    n_agents = ov.pop("n_agents", None)
    graph_params = ov.pop("graph_params", None)
    graph_params = {} if graph_params is None else graph_params
    if not isinstance(graph_params, dict) or not all(isinstance(k, str) for k in graph_params):
        raise InvalidParameterError(f"graph_params: must be a dict of family parameters keyed by name (str), "
                                    f"e.g. {{'p': 0.2}}; got {brief(graph_params)}")
    if graph_spec is None and (n_agents is not None or graph_params != {} or "graph_seed" in overrides):
        graph_spec = base.graph.name if base.graph.name != "custom" else None
        if graph_spec is None:
            given = [k for k in ("n_agents", "graph_params", "graph_seed") if k in overrides]
            raise InvalidParameterError(f"{', '.join(given)}: cannot rebuild scenario {base.name!r}'s "
                                        "custom graph from a family; pass graph= too")
    graph = base.graph
    if graph_spec is not None:
        if n_agents is not None and (isinstance(n_agents, bool)
                                     or not isinstance(n_agents, (int, np.integer))):
            raise InvalidParameterError(f"n_agents: must be an int >= 2, got {brief(n_agents)}")
        if n_agents is None and isinstance(graph_spec, str):
            n_agents = base.graph.n
        graph = make_graph(graph_spec, n_agents, seed=int(graph_seed), **graph_params)
        if n_agents is not None and n_agents != graph.n:
            raise InvalidParameterError(f"n_agents: {n_agents} does not match the given graph's "
                                        f"{graph.n} nodes")
    elif n_agents is not None and n_agents != graph.n:
        raise InvalidParameterError(f"n_agents: {n_agents} does not match the graph's {graph.n} nodes")
    resized = not graph.same_topology(base.graph)
    fields: dict[str, Any] = {"graph": graph, "graph_seed": graph_seed}
    for key in ("alpha", "beta", "x0", "xi"):
        if key not in ov and resized and getattr(base, key) is not None:
            raise InvalidParameterError(
                f"{key}: scenario {base.name!r} fixes {key} for its own graph; "
                f"pass {key}= for the new graph (or {key}=None to draw it)"
            )
    fields.update(ov)  # (an inherited link_schedule is checked against the new graph too)
    scenario = dataclasses.replace(base, **fields)  # validated by Scenario.__post_init__
    limits.check_scenario(scenario)  # one episode must fit: refused here, before any env allocates
    return scenario


def _check_x0_within_bound(x0: tuple[float, ...] | None, x0_range: tuple[float, float], bound: float) -> None:
    """An episode must start inside the divergence guard: ``max |x0| <= divergence_bound``
    (otherwise it would end as diverged on its first step, its observations clipped)."""
    name, values = ("x0_range", x0_range) if x0 is None else ("x0", x0)
    reach = max(abs(v) for v in values)
    if reach > bound:
        raise InvalidParameterError(
            f"{name}: initial states up to |x0| = {reach:g} lie beyond divergence_bound={bound:g}; "
            f"allowed: max |x0| <= divergence_bound (raise divergence_bound or shrink {name})"
        )


def _schedule(value: Any) -> tuple[tuple[tuple[int, int], ...], ...] | None:
    """A schedule of edge sets: each a :class:`Graph`, a networkx graph or a sequence of pairs."""
    if value is None:
        return None
    msg = ("link_schedule: must be a non-empty list of graphs, each a list of undirected edges (i, j) "
           f"(or a Graph / networkx graph); got {brief(value)}")
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise InvalidParameterError(msg)
    out: list[tuple[tuple[int, int], ...]] = []
    for k, g in enumerate(value):
        weighted = (g.weighted if isinstance(g, Graph) else isinstance(g, nx.Graph)
                    and any(w is not None for *_, w in g.edges(data="weight")))
        if weighted:
            raise InvalidParameterError(f"link_schedule: graph {k} carries edge weights; a schedule lists "
                                        "which links are up (the reference weights are the designed "
                                        "graph's xi), so give its edges only")
        if isinstance(g, Graph):
            pairs: Any = g.edges.tolist()
        elif hasattr(g, "edges") and callable(g.edges):
            pairs = list(g.edges())
        else:
            pairs = g
        try:
            ends = [(a, b) for a, b in pairs]
        except (TypeError, ValueError):
            raise InvalidParameterError(msg) from None
        bad = [v for e in ends for v in e if not is_integer(v)]
        if bad:
            raise InvalidParameterError(f"link_schedule: graph {k} is a list of undirected edges (i, j) "
                                        "whose node ids must be integers (Python or numpy); "
                                        f"got {brief(bad[0])}")
        edges = sorted({(min(int(a), int(b)), max(int(a), int(b))) for a, b in ends})
        out.append(tuple(edges))
    if not out:
        raise InvalidParameterError(msg)
    return tuple(out)
