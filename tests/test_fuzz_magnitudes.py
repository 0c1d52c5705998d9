"""Extreme-but-finite magnitudes for every float parameter of the scenario layer.

The parameters are enumerated from the code, not listed by hand: the float fields of
:class:`~consensus_env.scenarios.Scenario` (scalars, ``(low, high)`` ranges and per-agent /
per-edge vectors, from its type hints), the float parameters of the graph families
(:data:`~consensus_env.graphs.FAMILY_PARAMS`), and the float arguments of the link and channel
models (:class:`~consensus_env.links.LinkProcess`, :class:`~consensus_env.channels.Channel`,
from their signatures). Each is tried across the magnitudes of :data:`MAGNITUDES` (0, -0,
subnormals, 1e-300 ... 1e300, float64's largest value, and their negatives), alone
(:func:`test_every_float_parameter_at_every_magnitude`) and several at once
(:func:`test_several_parameters_at_extreme_magnitudes`, hypothesis).

Every probe ends in one of two ways, and anything else fails the test:

* a typed error at construction: a :class:`~consensus_env.errors.ConsensusEnvError` that is a
  ``ValueError`` or ``TypeError`` and names the parameter;
* a run: ``consensus_env.parallel_env(...)`` with the override, reset and a few steps of random
  actions, whose observations, rewards, ``state()`` and infos are all finite (and no floating-point
  warning is raised: the test configuration turns RuntimeWarnings into errors).

The counts (probes tried, typed errors, runs, anything else) go to ``FUZZ_STATS`` (printed at the
end of the session by ``tests/conftest.py``, keys ``magnitude_*``); "anything else" must be 0.
The environment engine's own cases (huge reference weights, a huge ``dt``, reference weights
beyond float32 in graph observations) are at the end.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import FUZZ_STATS
from hypothesis import given
from hypothesis import strategies as st

import consensus_env as ce
from consensus_env.channels import Channel
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from consensus_env.graphs import FAMILY_PARAMS, make_graph
from consensus_env.links import LinkProcess
from consensus_env.scenarios import Scenario

STEPS = 3
FLOAT_MAX = float(np.finfo(np.float64).max)
_POSITIVE = [5e-324, 1e-320, 2.2250738585072014e-308, 1e-300, 1e-200, 1e-100, 1e-30, 1e-10, 1e-3, 0.5, 1.0,
             2.0, 1e3, 1e10, 1e30, 1e100, 1e200, 1e300, 1e307, FLOAT_MAX]
#: The magnitudes every float parameter is tried at: 0, -0, subnormals, 1e-300 .. 1e300, the
#: largest float64, and their negatives.
MAGNITUDES: list[float] = [0.0, -0.0, *_POSITIVE, *(-v for v in _POSITIVE)]


def count(key: str, k: int = 1) -> None:
    FUZZ_STATS[f"magnitude_{key}"] = FUZZ_STATS.get(f"magnitude_{key}", 0) + k


# ============================================================================ the parameters, from the code
def scenario_float_fields() -> dict[str, str]:
    """Float fields of Scenario by kind: ``"scalar"`` (float), ``"range"`` (tuple[float, float])
    or ``"vector"`` (tuple[float, ...] | None), from its type hints."""
    hints = typing.get_type_hints(Scenario)
    kinds: dict[str, str] = {}
    for f in dataclasses.fields(Scenario):
        hint = hints[f.name]
        if hint is float:
            kinds[f.name] = "scalar"
        elif hint == tuple[float, float]:
            kinds[f.name] = "range"
        elif hint == tuple[float, ...] | None:
            kinds[f.name] = "vector"
    return kinds


def graph_float_params() -> list[tuple[str, str]]:
    """``(family, parameter)`` of every float parameter of the graph families."""
    return [(fam, p) for fam, params in FAMILY_PARAMS.items() for p, kind in params.items() if kind is float]


def float_arguments(fn: Callable[..., Any]) -> list[str]:
    """Keyword arguments of ``fn`` annotated ``float``."""
    hints = typing.get_type_hints(fn)
    return [name for name in inspect.signature(fn).parameters if hints.get(name) is float]


SCENARIO_FIELDS = scenario_float_fields()
GRAPH_PARAMS = graph_float_params()
LINK_ARGS = float_arguments(LinkProcess.__init__)
CHANNEL_ARGS = float_arguments(Channel.__init__)

#: Where a parameter acts: the scenario and companion overrides that make it matter (a field
#: not listed here is fuzzed on the "constant" scenario, so a new field is fuzzed too).
CONTEXTS: dict[str, list[tuple[str, dict[str, Any]]]] = {
    "amplitude": [("time-varying", {}), ("time-varying", {"variation": "smooth-random"})],
    "frequency": [("time-varying", {}), ("time-varying", {"variation": "smooth-random"})],
    "antagonistic_fraction": [("antagonistic", {})],
    "link_drop_prob": [("constant", {"link_model": "bernoulli"})],
    "link_mean_up": [("constant", {"link_model": "markov"})],
    "link_mean_down": [("constant", {"link_model": "markov"})],
    "link_schedule_period": [("constant", {"n_agents": 4, "link_model": "schedule",
                                           "link_schedule": [[(0, 1), (2, 3)], [(1, 2), (0, 3)]]})],
    "obs_noise_std": [("constant", {})],
    "own_noise_std": [("constant", {})],
    "quantisation_step": [("constant", {}), ("constant", {"obs_noise_std": 0.1})],
    "alpha": [("paper-a", {}), ("time-varying", {"n_agents": 4})],
    "beta": [("paper-c", {}), ("time-varying", {"n_agents": 4})],
    "xi": [("paper-a", {}), ("constant", {"n_agents": 4}), ("time-varying", {"n_agents": 4})],
    "x0": [("paper-a", {}), ("constant", {"n_agents": 4, "divergence_bound": 1e300})],
    "x0_range": [("constant", {}), ("constant", {"divergence_bound": 1e300})],
    "divergence_bound": [("constant", {}), ("constant", {"x0_range": (0.0, 0.0)})],
    "u_max": [("paper-d", {}), ("constant", {"divergence_bound": 1e300})],
    "alpha_range": [("constant", {}), ("time-varying", {})],
    "beta_range": [("constant", {}), ("antagonistic", {})],
}


def vector_size(field: str, scenario: str, extra: dict[str, Any]) -> int:
    g = ce.make_scenario(scenario, **{k: v for k, v in extra.items() if k == "n_agents"}).graph
    return {"alpha": g.n, "x0": g.n, "beta": g.num_directed_edges, "xi": g.m}[field]


def forms(field: str, kind: str, v: float, size: int) -> list[Any]:
    """The values a field takes for magnitude ``v``."""
    if kind == "scalar":
        return [v]
    if kind == "range":
        return [(v, v), (min(0.0, v), max(0.0, v)), (-abs(v), abs(v))]
    return [(v,) * size, (1.0,) * (size - 1) + (v,)]


# ============================================================================ one probe
def finite(tree: Any) -> bool:
    """Whether every number in a nest of dicts / arrays / scalars is finite."""
    if isinstance(tree, dict):
        return all(finite(v) for v in tree.values())
    if isinstance(tree, (list, tuple)):
        return all(finite(v) for v in tree)
    if isinstance(tree, (bool, np.bool_, str)) or tree is None:
        return True
    return bool(np.all(np.isfinite(np.asarray(tree, dtype=np.float64))))


def typed_and_named(exc: BaseException, names: tuple[str, ...]) -> bool:
    return (isinstance(exc, ConsensusEnvError) and isinstance(exc, (ValueError, TypeError))
            and any(name in str(exc) for name in names))


def probe(scenario: str, overrides: dict[str, Any], names: tuple[str, ...], seed: int = 0,
          counted: bool = True) -> str | None:
    """Build, reset and step an env; ``None`` if it ended one of the two allowed ways, else a
    description of what happened (counted in ``FUZZ_STATS`` unless ``counted=False``)."""
    if not counted:
        saved = dict(FUZZ_STATS)
        try:
            return probe(scenario, overrides, names, seed)
        finally:
            FUZZ_STATS.clear()
            FUZZ_STATS.update(saved)
    count("probes")
    try:
        env = ce.parallel_env(scenario, max_cycles=STEPS + 2, **overrides)
    except Exception as exc:
        if typed_and_named(exc, names):
            count("typed_errors")
            return None
        count("other")
        return f"{scenario} {overrides}: construction raised {type(exc).__name__}: {exc}"
    try:
        obs, infos = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        seen = [("obs", obs), ("infos", infos), ("state", env.state())]
        for _ in range(STEPS):
            if not env.agents:
                break
            actions = {a: rng.uniform(-1, 1, 1).astype(np.float32) for a in env.agents}
            obs, rew, _, _, infos = env.step(actions)
            seen += [("obs", obs), ("rewards", rew), ("infos", infos), ("state", env.state())]
        FUZZ_STATS["env_steps"] = FUZZ_STATS.get("env_steps", 0) + STEPS
        count("env_steps", STEPS)
    except Exception as exc:
        count("other")
        return f"{scenario} {overrides}: the run raised {type(exc).__name__}: {exc}"
    bad = [what for what, value in seen if not finite(value)]
    if bad:
        count("other")
        return f"{scenario} {overrides}: non-finite {sorted(set(bad))}"
    count("runs")
    return None


# ============================================================================ each parameter, each magnitude
def test_the_enumeration_finds_the_parameters() -> None:
    """A guard on the enumeration itself (a refactor must not silently shrink the fuzz)."""
    assert {"u_max", "divergence_bound", "amplitude", "frequency", "quantisation_step", "link_drop_prob",
            "link_mean_up", "link_mean_down", "link_schedule_period", "obs_noise_std", "own_noise_std",
            "antagonistic_fraction"} <= {k for k, v in SCENARIO_FIELDS.items() if v == "scalar"}
    ranges = {k for k, v in SCENARIO_FIELDS.items() if v == "range"}
    assert ranges == {"alpha_range", "beta_range", "x0_range"}
    assert {k for k, v in SCENARIO_FIELDS.items() if v == "vector"} == {"alpha", "beta", "xi", "x0"}
    assert ("erdos-renyi", "p") in GRAPH_PARAMS and ("small-world", "p") in GRAPH_PARAMS
    assert {"dt", "drop_prob", "mean_up", "mean_down", "period"} <= set(LINK_ARGS)
    assert {"noise_std", "own_noise_std", "quantisation_step"} <= set(CHANNEL_ARGS)


@pytest.mark.parametrize("field", sorted(SCENARIO_FIELDS))
def test_every_float_parameter_at_every_magnitude(field: str) -> None:
    kind = SCENARIO_FIELDS[field]
    failures: list[str] = []
    for scenario, extra in CONTEXTS.get(field, [("constant", {})]):
        size = vector_size(field, scenario, extra) if kind == "vector" else 0
        for v in MAGNITUDES:
            for value in forms(field, kind, v, size):
                overrides = {**extra, field: value}
                outcome = probe(scenario, overrides, (field,))
                if outcome is not None:
                    failures.append(outcome)
    assert not failures, f"{len(failures)} probes neither refused nor ran finite:\n" + "\n".join(failures[:9])


@pytest.mark.parametrize(("family", "param"), GRAPH_PARAMS)
def test_every_graph_float_parameter_at_every_magnitude(family: str, param: str) -> None:
    failures: list[str] = []
    for v in MAGNITUDES:
        outcome = probe("constant", {"graph": family, "n_agents": 8, "graph_params": {param: v}}, (param,))
        if outcome is not None:
            failures.append(outcome)
    assert not failures, "\n".join(failures[:20])


# ============================================================================ link and channel models
LINK_MODELS_OF: dict[str, tuple[str, ...]] = {"drop_prob": ("bernoulli",), "mean_up": ("markov",),
                                              "mean_down": ("markov",), "period": ("schedule",),
                                              "dt": ("bernoulli", "markov", "schedule")}
_LINK_NAMES = {"drop_prob": "link_drop_prob", "mean_up": "link_mean_up", "mean_down": "link_mean_down",
               "period": "link_schedule_period", "dt": "dt"}


@pytest.mark.parametrize("arg", LINK_ARGS)
def test_link_process_float_arguments_at_every_magnitude(arg: str) -> None:
    g = make_graph("ring", 5)
    schedule = [((0, 1), (2, 3)), ((1, 2), (3, 4), (0, 4))]
    failures: list[str] = []
    for model in LINK_MODELS_OF.get(arg, ("bernoulli", "markov", "schedule")):
        for v in MAGNITUDES:
            count("probes")
            kw: dict[str, Any] = {"dt": 0.01, "model": model, "drop_prob": 0.2, "mean_up": 1.0,
                                  "mean_down": 0.5, "schedule": schedule, "period": 0.05, arg: v}
            try:
                lp = LinkProcess(g, batch_size=2, **kw)
            except Exception as exc:
                if typed_and_named(exc, (_LINK_NAMES[arg], arg)):
                    count("typed_errors")
                    continue
                count("other")
                failures.append(f"{model} {arg}={v!r}: {type(exc).__name__}: {exc}")
                continue
            rngs = [np.random.default_rng(1), np.random.default_rng(2)]
            try:
                lp.reset_rows(np.arange(2), rngs)
                for _ in range(STEPS):
                    lp.advance(np.arange(2), rngs)
                ok = (finite(lp.stats()) and finite(lp.directed()) and finite(lp.lambda2)
                      and 0.0 <= lp.stationary_up <= 1.0 and lp.up.dtype == bool)
            except Exception as exc:
                ok, exc_text = False, f"{type(exc).__name__}: {exc}"
            else:
                exc_text = "non-finite statistics or an up-fraction outside [0, 1]"
            if ok:
                count("runs")
            else:
                count("other")
                failures.append(f"{model} {arg}={v!r}: {exc_text}")
    assert not failures, "\n".join(failures[:20])


_CHANNEL_NAMES = {"noise_std": "obs_noise_std"}


@pytest.mark.parametrize("arg", CHANNEL_ARGS)
@pytest.mark.parametrize("bound", [1e6, 1e15])
def test_channel_float_arguments_at_every_magnitude(arg: str, bound: float) -> None:
    from consensus_env.observations import LocalObservation

    g = make_graph("small-world", 7)
    builder = LocalObservation(g, dtype=np.float64)
    mask = (g.neighbor_table >= 0)[None].astype(np.float64)
    failures: list[str] = []
    for v in MAGNITUDES:
        count("probes")
        try:
            ch = Channel(g, batch_size=2, delay_steps=1, **{"noise_std": 0.1, arg: v})
        except Exception as exc:
            if typed_and_named(exc, (_CHANNEL_NAMES.get(arg, arg),)):
                count("typed_errors")
                continue
            count("other")
            failures.append(f"{arg}={v!r}: {type(exc).__name__}: {exc}")
            continue
        rng = np.random.default_rng(0)
        rngs = [np.random.default_rng(3), np.random.default_rng(4)]
        x, r = rng.uniform(-bound, bound, (2, 7)), rng.uniform(-bound, bound, (2, 7))
        try:
            ch.reset_rows(np.arange(2), x, r, rngs)
            outs = []
            for _ in range(STEPS):
                ch.push(x, r, np.arange(2), rngs)
                outs.append(ch.apply(builder.build(x, r), builder.slices, x, r, mask, bound=bound))
            ok = finite(outs)
            text = "non-finite received values"
        except Exception as exc:
            ok, text = False, f"{type(exc).__name__}: {exc}"
        if ok:
            count("runs")
        else:
            count("other")
            failures.append(f"{arg}={v!r}: {text}")
    assert not failures, "\n".join(failures[:20])


# ============================================================================ several at once (hypothesis)
SCALARS = sorted(k for k, v in SCENARIO_FIELDS.items() if v == "scalar")
RANGES = sorted(k for k, v in SCENARIO_FIELDS.items() if v == "range")
magnitudes = st.sampled_from(MAGNITUDES) | st.builds(
    lambda m, e, s: s * m * 10.0**e, st.floats(1.0, 9.99), st.integers(-300, 300),
    st.sampled_from([1.0, -1.0]))


@st.composite
def extreme_overrides(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    scenario = draw(st.sampled_from(["paper-a", "paper-d", "constant", "time-varying", "antagonistic"]))
    ov: dict[str, Any] = {}
    if scenario != "paper-a" and draw(st.booleans()):
        ov["link_model"] = draw(st.sampled_from(["bernoulli", "markov"]))
    for name in draw(st.lists(st.sampled_from(SCALARS + RANGES), min_size=2, max_size=4, unique=True)):
        if name in RANGES:
            a, b = draw(magnitudes), draw(magnitudes)
            ov[name] = (min(a, b), max(a, b))
        else:
            ov[name] = draw(magnitudes)
    if scenario.startswith("paper-") and draw(st.booleans()):
        ov["xi"] = (draw(magnitudes), draw(magnitudes))
    return scenario, ov


@given(extreme_overrides(), st.integers(0, 2**16))
def test_several_parameters_at_extreme_magnitudes(case: tuple[str, dict[str, Any]], seed: int) -> None:
    scenario, ov = case
    names = tuple(k for k in ov if k != "link_model")
    outcome = probe(scenario, ov, names, seed)
    assert outcome is None, outcome


# ============================================================================ engine gaps
@pytest.mark.parametrize("xi", [1e41, 1e100, 1e300])
def test_engine_huge_reference_weights_stay_finite_or_are_refused(xi: float) -> None:
    outcome = probe("paper-a", {"xi": (xi, xi)}, ("xi", "dt"), counted=False)
    assert outcome is None, outcome


def test_engine_graph_obs_with_reference_weights_beyond_float32() -> None:
    """Reference weights beyond float32's range: refused where they would be observed in float32
    (graph_obs), naming xi and the bound, whatever the step; observed finitely in float64."""
    for dt in (0.01, 1e-40):  # (1e-40: the reference step itself would be accurate)
        with pytest.raises(InvalidParameterError, match="xi"):
            ce.parallel_env("constant", n_agents=4, xi=[1e39] * 4, graph_obs=True, dt=dt)
    env = ce.parallel_env("constant", n_agents=4, xi=[1e39] * 4, graph_obs=True, dt=1e-40,
                          obs_dtype=np.float64)
    obs, _ = env.reset(seed=0)
    assert all(np.all(np.isfinite(o)) for o in obs.values())
    assert np.all(np.isfinite(env.observation_space("agent_0").high))


def test_engine_huge_dt_stays_finite_or_is_refused() -> None:
    outcome = probe("paper-a", {"dt": 1e39}, ("dt",), counted=False)
    assert outcome is None, outcome


def test_magnitude_counts_add_up_and_nothing_else_happened() -> None:
    """Runs last in this module: every probe so far was a typed error or a finite run (the totals
    are printed at the end of the session)."""
    if not FUZZ_STATS.get("magnitude_probes"):
        pytest.skip("no magnitude probe ran in this session (selected alone)")
    typed, runs = FUZZ_STATS.get("magnitude_typed_errors", 0), FUZZ_STATS.get("magnitude_runs", 0)
    other = FUZZ_STATS.get("magnitude_other", 0)
    assert typed + runs + other == FUZZ_STATS["magnitude_probes"]
    assert other == 0
