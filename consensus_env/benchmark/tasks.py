"""The frozen, versioned benchmark tasks (v1 and v2).

A :class:`Task` fixes everything a result depends on: the scenario and its overrides, ``dt``, the
integrator (method and RK4 substeps, explicit: never an automatic rule), the horizon, the
observation options, the reward, the action scaling, the instance transform, the
training budget (agent-steps) and disjoint instance-seed ranges for training, validation
(tuning the classical baselines) and test (every reported number). A task never changes: a
change is a new version (``Ring10-v2``), and the old one keeps working. Its
:meth:`Task.definition_hash` covers all of it, the drawn graph included; the tests hold each
v1 hash to a stored value.

========================  ===================================================================
task                      what makes it hard
========================  ===================================================================
``Paper3-v1``             sanity: the paper's 3-agent line, Remark 1 case (d) coefficients
``Ring10-v1``             10-agent ring, random constant coefficients (the paper's setting)
``Ring10TV-v1``           time variation of amplitude 0.5 at 3 rad/s (beyond slow variation)
``Ring10Sat-v1``          open-loop unstable plant, actuators saturating at ``u_max = 1``
``SmallWorld20Links-v1``  Markov link failures (mean up 2 s, down 0.5 s)
``SmallWorld20Noisy-v1``  neighbour values with noise (std 0.05) and 3 steps (0.15 s) of delay
``SmallWorld100-v1``      100 agents on a small-world graph
``Ring10Sat-v2``          ``Ring10Sat`` with the actuator's force the same for every instance
                          (plain observations, ``u = u_max a``) and initial states that every
                          classical controller, the oracle included, keeps bounded
``SmallWorldScale-v2``    train on 20 agents, test unchanged on 1,000 and 10,000 agents of the
                          same small-world family (scale transfer)
========================  ===================================================================

The generalisation tasks (suite ``"generalisation"``) train on a 20-agent small-world graph and
test on several distributions (their :class:`TestCase` s, the first the training distribution
itself, so a table shows the gap next to the in-distribution result):

=========================  ==================================================================
task                       test cases
=========================  ==================================================================
``SplitSize-v1``           50 and 100 agents (other graphs of the family)
``SplitFamily-v1``         a ring, a grid, an Erdos-Renyi and a scale-free graph of 20 agents
``SplitLinks-v1``          trained under mild Markov link failures; tested without, under
                           harsher Markov and Bernoulli failures, and switching through two
                           halves and three thirds of the edges (``schedule_groups``)
``SplitCoefficients-v1``   coefficient ranges (0.25, 2) and (0.1, 3), 30 % antagonistic edges
``SplitTimeVariation-v1``  sinusoidal and smooth random time variation
``SplitInformation-v1``    noise, delay, quantisation, and all of them under link failures
=========================  ==================================================================

Their integrator suits every case (``rk4`` with the substeps the worst case needs where a case
varies in time, fails links or has more than 64 agents; else ``exact``), and ``max_degree``
covers the largest degree of any case's graph. ``SplitInformation-v1`` keeps the instances'
scale (its noise and quantisation are absolute).

Every task uses the ``"log_error"`` reward (its undiscounted return is ``-K J``, ``J`` the
primary metric :func:`consensus_env.metrics.log_consensus_error`) and observations with the
previous action and ``t / T``. The v1 tasks and ``SmallWorldScale-v2`` use scale-free observations
and actions ``u_i = min(10 s_i, u_max) a_i``, ``a_i`` in ``[-1, 1]``
(:mod:`consensus_env.observations`); ``Ring10Sat-v2`` plain observations and ``u_i = u_max a_i``.
Initial states are drawn from the scenario, then negated
with probability 1/2, scaled by ``10**U(-1, 1)`` and shifted by ``U(-1.5, 1.5)`` widths of their
range (:mod:`consensus_env.benchmark.instances`), except where the scale is physical: with a
binding ``u_max`` (``Ring10Sat``) and with absolute noise (``SmallWorld20Noisy``) the scale
stays 1. Elsewhere ``u_max = 1e4`` never binds, so the problem is linear and scale-equivariant.

Why the v2 tasks exist. ``Ring10Sat-v1``'s scale-free action ``u_i = min(10 s_i, 1) a_i`` means a
different force on every instance where ``u_max`` binds, and ``s_i`` is not observed; and 8 of its
64 test instances diverge under every controller, the oracle included. ``Ring10Sat-v2`` observes
plain values and acts with the actuator's own range, and draws initial states from
``U(-0.5, 0.5)`` shifted by ``U(-0.5, 0.5)`` (no classical controller diverges on its test seeds;
zero input does on about one in seven). ``SmallWorldScale-v2`` is a generalisation task: its test
side is a tuple of :class:`TestCase` scenarios (here larger ``n``), and its observations have 8
neighbour slots (``max_degree``), so one policy reads every graph of the family. The v2 tasks also
declare the tuning space of the classical baselines (``tuning_k_max``): the gain stays inside the
sampled-data stable range ``k < 2 / dt`` with a 10 % margin.

Fields added after v1 enter :meth:`Task.definition` only where they differ from their defaults, so
the v1 hashes hold.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from functools import cache
from typing import Any

import numpy as np

from consensus_env.benchmark.instances import SYMMETRY_CASES, TaskScenario, task_scenario
from consensus_env.errors import InvalidParameterError
from consensus_env.links import alternating_schedule
from consensus_env.scenarios import Scenario, make_scenario

INTERFACES: tuple[str, ...] = ("learner", "controller")
SPLITS: tuple[str, ...] = ("train", "validation", "test")
GYM_NAMESPACE = "consensus_env"
#: Engine rows one training seed may use (:meth:`Task.train_seed_base`).
TRAIN_SEED_STRIDE = 1000
#: ``u_max`` of the tasks whose actuators are not the point: it never binds.
UNBOUNDED_U_MAX = 1e4
_RANDOM_X0: dict[str, Any] = {"x0_sign": 0, "x0_log10_scale": (-1.0, 1.0), "x0_shift": (-1.5, 1.5)}
_FIXED_SCALE_X0: dict[str, Any] = {"x0_sign": 0, "x0_log10_scale": (0.0, 0.0), "x0_shift": (-1.5, 1.5)}


@dataclass(frozen=True)
class TestCase:
    """One scenario of a generalisation task's test side: ``overrides`` on top of the task's own
    (the same instance transform), scored on the first ``test_count`` test seeds (``None``: all).
    ``schedule_groups > 0`` switches the case's graph through that many subgraphs
    (``link_model="schedule"`` with :func:`~consensus_env.links.alternating_schedule` of the
    case's graph)."""

    label: str
    overrides: tuple[tuple[str, Any], ...] = ()
    test_count: int | None = None
    schedule_groups: int = 0

    __test__ = False  # (not a pytest test class)


@dataclass(frozen=True)
class Task:
    """One benchmark task (module docstring). Build envs with :meth:`make_env_kwargs`.

    Attributes:
        name, version: the task id is ``f"{name}-v{version}"``, the Gymnasium id
            ``f"consensus_env/{name}-v{version}"``.
        summary: what makes the task hard (one line).
        scenario, overrides: :func:`~consensus_env.make_scenario` name and overrides.
        dt: control step (s); max_cycles: steps per episode ``K`` (horizon ``K dt``).
        method, substeps: the core's integrator (``"exact"`` zero-order hold, or ``"rk4"`` with
            ``substeps`` RK4 substeps per step; 1 for exact).
        budget: training budget in agent-steps (SB3 timesteps of the parameter-shared env).
        paper_theory: the paper's assumptions hold (no saturation, failures, noise, fast variation).
        x0_sign, x0_log10_scale, x0_shift: the instance transform (:class:`TaskScenario`).
        prev_action, time_feature: observation options; action_gain: ``kappa`` of ``u = kappa s a``.
        reward: the env's reward kind.
        train_seeds, validation_seeds, test_seeds: half-open instance-seed ranges ``[start, stop)``.
        scale_free: the learner's observations and actions are scale-free (else plain values and
            ``u = u_max a``).
        max_degree: neighbour slots of the learner's observations (``None``: the graph's).
        test_cases: the test side of a generalisation task (empty: the task's own scenario).
        tuning_k_max: the largest gain ``k`` the tuning of the classical baselines searches
            (``None``: the v1 space, up to 100).
    """

    name: str
    version: int
    summary: str = field(compare=False)
    scenario: str
    overrides: tuple[tuple[str, Any], ...]
    dt: float
    max_cycles: int
    budget: int
    paper_theory: bool
    method: str
    substeps: int
    x0_sign: int = 0
    x0_log10_scale: tuple[float, float] = (-1.0, 1.0)
    x0_shift: tuple[float, float] = (-1.5, 1.5)
    prev_action: bool = True
    time_feature: bool = True
    action_gain: float = 10.0
    reward: str = "log_error"
    train_seeds: tuple[int, int] = (0, 1_000_000)
    validation_seeds: tuple[int, int] = (1_000_000, 1_000_032)
    test_seeds: tuple[int, int] = (2_000_000, 2_000_064)
    scale_free: bool = True
    max_degree: int | None = None
    test_cases: tuple[TestCase, ...] = ()
    tuning_k_max: float | None = None

    # ------------------------------------------------------------------ names
    @property
    def id(self) -> str:
        """``"Ring10-v1"``: what ``--task`` takes."""
        return f"{self.name}-v{self.version}"

    @property
    def gym_id(self) -> str:
        """``"consensus_env/Ring10-v1"``."""
        return f"{GYM_NAMESPACE}/{self.id}"

    @property
    def integrator(self) -> str:
        """``"exact"`` or ``"rk4 x4"`` (four RK4 substeps per step)."""
        return self.method if self.method == "exact" else f"{self.method} x{self.substeps}"

    @property
    def horizon(self) -> float:
        """Episode length in seconds."""
        return self.max_cycles * self.dt

    # ------------------------------------------------------------------ scenario and envs
    def build_scenario(self, symmetry: str | None = None, case: str | None = None) -> TaskScenario:
        """The task's :class:`TaskScenario`; ``symmetry`` (a :data:`SYMMETRY_CASES` name) replaces
        the random instance transform by that fixed one; ``case`` (a :class:`TestCase` label)
        builds that test case's scenario."""
        return _build(self, symmetry, case)

    def test_case(self, label: str) -> TestCase:
        """The test case of label ``label``."""
        for c in self.test_cases:
            if c.label == label:
                return c
        known = [c.label for c in self.test_cases]
        raise InvalidParameterError(f"case: {self.id} has no test case {label!r}; known: {known}")

    @property
    def n_agents(self) -> int:
        return self.build_scenario().n_agents

    def make_env_kwargs(self, interface: str = "learner", *, symmetry: str | None = None,
                        case: str | None = None) -> dict[str, Any]:
        """Keyword arguments of any env of the package for this task (``parallel_env``,
        ``gym.make("consensus_env/Consensus-v0", ...)``, the vector and SB3 envs,
        :class:`~consensus_env.envs.batched.BatchedConsensusEnv`).

        ``interface="learner"``: the task's observations and actions (scale-free where
        :attr:`scale_free`, with :attr:`max_degree` slots); the ``"controller"`` one: plain float64
        values, ``u = u_max a`` (for classical controllers; the same dynamics, instances and
        rewards). ``case``: a test case's scenario (:attr:`test_cases`).
        """
        if interface not in INTERFACES:
            raise InvalidParameterError(f"interface: must be one of {list(INTERFACES)}, got {interface!r}")
        kw: dict[str, Any] = {"scenario": self.build_scenario(symmetry, case), "dt": self.dt,
                              "max_cycles": self.max_cycles, "reward": self.reward, "method": self.method,
                              "substeps": self.substeps}
        if interface == "learner":
            kw.update(prev_action=self.prev_action, time_feature=self.time_feature,
                      scale_free=self.scale_free)
            if self.scale_free:
                kw["action_gain"] = self.action_gain
            if self.max_degree is not None:
                kw["max_degree"] = self.max_degree
        else:
            kw["obs_dtype"] = np.float64
        return kw

    def seeds(self, split: str, count: int | None = None) -> list[int]:
        """The first ``count`` (default: all) instance seeds of ``split`` (train / validation / test)."""
        if split not in SPLITS:
            raise InvalidParameterError(f"split: must be one of {list(SPLITS)}, got {split!r}")
        start, stop = getattr(self, f"{split}_seeds")
        if count is not None:
            if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= stop - start:
                raise InvalidParameterError(f"count: must be an int in 1..{stop - start} ({split} seeds), "
                                            f"got {count!r}")
            stop = start + count
        return list(range(start, stop))

    def train_seed_base(self, seed: int, rows: int = 1) -> int:
        """The instance seed of row 0 of training seed ``seed``: row ``b`` of a learner's env draws its
        episode stream from instance seed ``train_start + TRAIN_SEED_STRIDE * seed + b`` (``rows <=``
        :data:`TRAIN_SEED_STRIDE`), inside the train range, so two training seeds never share one."""
        start, stop = self.train_seeds
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InvalidParameterError(f"seed: must be an int >= 0, got {seed!r}")
        base = start + TRAIN_SEED_STRIDE * int(seed)
        if base + rows > stop or rows > TRAIN_SEED_STRIDE:
            last = (stop - start) // TRAIN_SEED_STRIDE - 1
            raise InvalidParameterError(f"seed: must be in 0..{last} for {self.id} (with at most "
                                        f"{TRAIN_SEED_STRIDE} rows), got {seed} ({rows} rows)")
        return base

    # ------------------------------------------------------------------ freezing
    def definition(self) -> dict[str, Any]:
        """Everything the task fixes, as plain JSON values (the built scenarios included). Fields
        of :data:`LATER_FIELDS` enter only where they differ from their defaults."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.compare and not (f.name in LATER_FIELDS and value == f.default):
                out[f.name] = _plain(value)
        out["scenario_built"] = _scenario_dict(self.build_scenario())
        if self.test_cases:
            out["test_cases_built"] = {c.label: _scenario_dict(self.build_scenario(case=c.label))
                                       for c in self.test_cases}
        return out

    def definition_hash(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of :meth:`definition`."""
        return _hash(self)

    def describe(self) -> str:
        """One line: id, agents, horizon, integrator, budget, what makes it hard."""
        theory = "paper's theory applies" if self.paper_theory else "beyond the paper's theory"
        return (f"{self.id}: n={self.n_agents}, {self.max_cycles} steps of {self.dt:g} s "
                f"({self.integrator}), budget {self.budget:,} agent-steps; {self.summary} ({theory})")


#: Task fields added after v1: in :meth:`Task.definition` only where they are not the default.
LATER_FIELDS: tuple[str, ...] = ("scale_free", "max_degree", "test_cases", "tuning_k_max")


@cache
def _hash(task: Task) -> str:
    text = json.dumps(task.definition(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@cache
def _build(task: Task, symmetry: str | None, case: str | None = None) -> TaskScenario:
    overrides = dict(task.overrides)
    if case is not None:
        overrides.update(task.test_case(case).overrides)
    base = make_scenario(task.scenario, **overrides)
    groups = task.test_case(case).schedule_groups if case is not None else 0
    if groups:
        base = base.replace(link_model="schedule", link_schedule=alternating_schedule(base.graph, groups))
    transform: dict[str, Any] = {"x0_sign": task.x0_sign, "x0_log10_scale": task.x0_log10_scale,
                                 "x0_shift": task.x0_shift}
    if symmetry is not None:
        if symmetry not in SYMMETRY_CASES:
            raise InvalidParameterError(f"symmetry: must be one of {list(SYMMETRY_CASES)}, got {symmetry!r}")
        transform = dict(SYMMETRY_CASES[symmetry])
    name = task.id if case is None else f"{task.id}/{case}"
    return dataclasses.replace(task_scenario(base, **transform), name=name)


def _plain(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else str(f)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, TestCase):
        out = {"label": v.label, "overrides": _plain(v.overrides), "test_count": v.test_count}
        if v.schedule_groups:
            out["schedule_groups"] = v.schedule_groups
        return out
    return v


#: The scenario fields a v1 definition covers (fields added to :class:`Scenario` later, at values
#: that change nothing, leave the v1 hashes as they are).
V1_SCENARIO_FIELDS: tuple[str, ...] = (
    "graph", "alpha", "beta", "alpha_range", "beta_range", "antagonistic_fraction", "variation", "amplitude",
    "frequency", "xi", "x0", "x0_range", "u_max", "divergence_bound", "graph_seed", "link_model",
    "link_drop_prob", "link_mean_up", "link_mean_down", "link_schedule", "link_schedule_period",
    "obs_noise_std", "own_noise_std", "delay_steps", "quantisation_step", "x0_sign", "x0_log10_scale",
    "x0_shift")


def _scenario_dict(sc: Scenario) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in V1_SCENARIO_FIELDS:
        v = getattr(sc, name)
        if name == "graph":
            out[name] = {"n": v.n, "edges": v.edges.tolist()}
            if getattr(v, "weights", None) is not None:
                out[name]["weights"] = _plain(v.weights)
        else:
            out[name] = _plain(v)
    if sc.xi is None and getattr(sc.graph, "weights", None) is not None:  # the reference weights as built
        out["xi_built"] = _plain(sc.xi_array().tolist())
    return out


def _task(name: str, summary: str, scenario: str, *, version: int = 1, dt: float = 0.05,
          max_cycles: int = 200, budget: int, paper_theory: bool, method: str, substeps: int = 1,
          transform: Mapping[str, Any] = _RANDOM_X0, later: Mapping[str, Any] | None = None,
          **overrides: Any) -> Task:
    return Task(name=name, version=version, summary=summary, scenario=scenario,
                overrides=tuple(sorted(overrides.items())), dt=dt, max_cycles=max_cycles, budget=budget,
                paper_theory=paper_theory, method=method, substeps=substeps, **transform, **(later or {}))


#: The v2 tasks' tuning space: gains inside the sampled-data stable range ``k < 2 / dt`` (dt = 0.05)
#: with a 10 % margin.
V2_K_MAX = 0.9 * 2 / 0.05


TASKS: dict[str, Task] = {t.id: t for t in (
    _task("Paper3", "sanity: the paper's 3-agent line with Remark 1 case (d) coefficients, random x0",
          "paper-d", budget=200_000, paper_theory=True, method="exact", x0=None, x0_range=(0.0, 1.5),
          u_max=UNBOUNDED_U_MAX),
    _task("Ring10", "10-agent ring, random constant coefficients (the paper's setting)",
          "constant", budget=200_000, paper_theory=True, method="exact", u_max=UNBOUNDED_U_MAX),
    _task("Ring10TV", "fast, large time variation of the coefficients (amplitude 0.5 at 3 rad/s)",
          "time-varying", max_cycles=400, budget=200_000, paper_theory=False, method="rk4", substeps=4,
          amplitude=0.5, frequency=3.0, u_max=UNBOUNDED_U_MAX),
    _task("Ring10Sat", "open-loop unstable plant (alpha in d_i U(0.25, 0.75), beta in U(0.75, 1.5)) "
                       "with actuators saturating at u_max = 1",
          "constant", budget=200_000, paper_theory=False, method="exact", transform=_FIXED_SCALE_X0,
          alpha_range=(0.25, 0.75), beta_range=(0.75, 1.5), u_max=1.0),
    _task("SmallWorld20Links", "Markov link failures (mean up 2 s, down 0.5 s) on a 20-agent small-world "
                               "graph",
          "constant", budget=200_000, paper_theory=False, method="rk4", substeps=5, graph="small-world",
          n_agents=20, link_model="markov", link_mean_up=2.0, link_mean_down=0.5, u_max=UNBOUNDED_U_MAX),
    _task("SmallWorld20Noisy", "noisy (std 0.05) neighbour values, 3 steps (0.15 s) late, on a 20-agent "
                               "small-world graph",
          "constant", budget=200_000, paper_theory=False, method="exact", transform=_FIXED_SCALE_X0,
          graph="small-world", n_agents=20, obs_noise_std=0.05, delay_steps=3, u_max=UNBOUNDED_U_MAX),
    _task("SmallWorld100", "100 agents on a small-world graph, random constant coefficients",
          "constant", budget=300_000, paper_theory=True, method="rk4", substeps=6, graph="small-world",
          n_agents=100, graph_seed=1, u_max=UNBOUNDED_U_MAX),
    _task("Ring10Sat", "open-loop unstable plant (alpha in d_i U(0.25, 0.75), beta in U(0.75, 1.5)) "
                       "with actuators saturating at u_max = 1; plain observations, u = u_max a; "
                       "initial states every classical controller keeps bounded",
          "constant", version=2, budget=200_000, paper_theory=False, method="exact",
          transform={"x0_sign": 0, "x0_log10_scale": (0.0, 0.0), "x0_shift": (-0.5, 0.5)},
          later={"scale_free": False, "tuning_k_max": V2_K_MAX},
          alpha_range=(0.25, 0.75), beta_range=(0.75, 1.5), x0_range=(-0.5, 0.5), u_max=1.0),
    _task("SmallWorldScale", "scale transfer: train on a 20-agent small-world graph, test unchanged on "
                             "1,000 and 10,000 agents of the same family",
          "constant", version=2, budget=200_000, paper_theory=True, method="rk4", substeps=7,
          later={"max_degree": 8, "tuning_k_max": V2_K_MAX,
                 "test_cases": (TestCase("n20"),
                                TestCase("n1000", (("graph_seed", 1), ("n_agents", 1000)), test_count=32),
                                TestCase("n10000", (("graph_seed", 2), ("n_agents", 10_000)), test_count=8))},
          graph="small-world", n_agents=20, u_max=UNBOUNDED_U_MAX),
)}


def _case(label: str, *, test_count: int | None = None, schedule_groups: int = 0,
          **overrides: Any) -> TestCase:
    return TestCase(label, tuple(sorted(overrides.items())), test_count=test_count,
                    schedule_groups=schedule_groups)


#: The training side of the generalisation tasks: a 20-agent small-world graph.
_SW20: dict[str, Any] = {"graph": "small-world", "n_agents": 20, "u_max": UNBOUNDED_U_MAX}
_MILD_LINKS: dict[str, Any] = {"link_model": "markov", "link_mean_up": 5.0, "link_mean_down": 0.5}

#: The generalisation tasks: train on one distribution, test on several (the first the training
#: distribution itself, so a table shows the gap next to the in-distribution result).
GENERALISATION: tuple[Task, ...] = (
    _task("SplitSize", "size transfer: train on a 20-agent small-world graph, test on 50 and 100 agents "
                       "(other graphs of the family)",
          "constant", budget=200_000, paper_theory=True, method="rk4", substeps=6,
          later={"max_degree": 6, "test_cases": (_case("sw20"), _case("sw50", graph_seed=1, n_agents=50),
                                                 _case("sw100", graph_seed=2, n_agents=100))},
          **_SW20),
    _task("SplitFamily", "graph-family transfer: train on a 20-agent small-world graph, test on a ring, a "
                         "grid, an Erdos-Renyi and a scale-free graph of 20 agents",
          "constant", budget=200_000, paper_theory=True, method="exact",
          later={"max_degree": 12, "test_cases": (
              _case("sw20"), _case("ring20", graph="ring"), _case("grid20", graph="grid"),
              _case("er20", graph="erdos-renyi", graph_seed=1),
              _case("sf20", graph="scale-free", graph_seed=1))},
          **_SW20),
    _task("SplitLinks", "link-failure transfer: train under mild Markov failures (mean up 5 s, down 0.5 s), "
                        "test without, under harsher Markov and Bernoulli failures and under switching "
                        "through two halves and three thirds of the edges (each disconnected)",
          "constant", budget=200_000, paper_theory=False, method="rk4", substeps=5,
          later={"test_cases": (
              _case("mild"), _case("none", link_model="none"),
              _case("markov-harsh", link_mean_up=1.0, link_mean_down=1.0),
              _case("bernoulli-0.2", link_model="bernoulli", link_drop_prob=0.2),
              _case("schedule-halves", schedule_groups=2, link_schedule_period=0.5),
              _case("schedule-thirds", schedule_groups=3, link_schedule_period=0.5))},
          **_SW20, **_MILD_LINKS),
    _task("SplitCoefficients", "coefficient transfer: train with coefficients in U(0.5, 1.5), test with "
                               "wider ranges and 30 % antagonistic edges",
          "constant", budget=200_000, paper_theory=True, method="exact",
          later={"test_cases": (
              _case("base"), _case("wide", alpha_range=(0.25, 2.0), beta_range=(0.25, 2.0)),
              _case("wider", alpha_range=(0.1, 3.0), beta_range=(0.1, 3.0)),
              _case("antagonistic", antagonistic_fraction=0.3))},
          **_SW20),
    _task("SplitTimeVariation", "time-variation transfer: train with constant coefficients, test with "
                                "sinusoidal (amplitude 0.2 at 1 rad/s, 0.5 at 3 rad/s) and smooth random "
                                "ones",
          "constant", budget=200_000, paper_theory=False, method="rk4", substeps=9,
          later={"test_cases": (
              _case("constant"), _case("sin-0.2", variation="sinusoidal", amplitude=0.2, frequency=1.0),
              _case("sin-0.5-fast", variation="sinusoidal", amplitude=0.5, frequency=3.0),
              _case("smooth-random", variation="smooth-random", amplitude=0.3, frequency=2.0))},
          **_SW20),
    _task("SplitInformation", "information transfer: train with exact neighbour values, test with noise, "
                              "delay, quantisation and all of them under Markov link failures",
          "constant", budget=200_000, paper_theory=False, method="rk4", substeps=5, transform=_FIXED_SCALE_X0,
          later={"test_cases": (
              _case("exact"), _case("noise-0.01", obs_noise_std=0.01, own_noise_std=0.01),
              _case("noise-0.05", obs_noise_std=0.05), _case("delay-2", delay_steps=2),
              _case("delay-5", delay_steps=5), _case("quant-0.05", quantisation_step=0.05),
              _case("all", obs_noise_std=0.02, delay_steps=2, quantisation_step=0.02, link_model="markov",
                    link_mean_up=2.0, link_mean_down=0.5))},
          **_SW20),
)
TASKS.update((t.id, t) for t in GENERALISATION)


#: The benchmark's suites: the tasks a version of the benchmark reports (v2 keeps the v1 tasks it
#: did not mend), and the generalisation tasks.
SUITES: dict[str, tuple[str, ...]] = {
    "v1": tuple(t for t in TASKS if TASKS[t].version == 1 and not TASKS[t].test_cases),
    "v2": ("Paper3-v1", "Ring10-v1", "Ring10TV-v1", "Ring10Sat-v2", "SmallWorld20Links-v1",
           "SmallWorld20Noisy-v1", "SmallWorld100-v1", "SmallWorldScale-v2"),
    "generalisation": tuple(t.id for t in GENERALISATION),
}


def list_tasks() -> list[str]:
    """The ids of the benchmark tasks (``consensus-benchmark list`` prints them)."""
    return list(TASKS)


def select_tasks(names: Sequence[str]) -> list[Task]:
    """Task ids and groups -> tasks, in :func:`list_tasks` order without repeats. Groups: a suite
    name of :data:`SUITES` (``"v1"``, ``"v2"``, ``"generalisation"``), ``"all"`` (every task),
    ``"beyond-paper"`` (the v2 suite's tasks where the paper's theory does not apply)."""
    chosen: set[str] = set()
    for name in names:
        if name == "all":
            chosen.update(TASKS)
        elif name in SUITES:
            chosen.update(SUITES[name])
        elif name == "beyond-paper":
            chosen.update(t for t in SUITES["v2"] if not TASKS[t].paper_theory)
        else:
            chosen.add(get_task(name).id)
    return [TASKS[t] for t in TASKS if t in chosen]


def get_task(name: str) -> Task:
    """The task of id ``name`` (``"Ring10-v1"``; case-insensitive; the Gymnasium id works too)."""
    if isinstance(name, str):
        key = name.split("/", 1)[1] if name.startswith(GYM_NAMESPACE + "/") else name
        for task_id, task in TASKS.items():
            if task_id.lower() == key.lower():
                return task
    raise InvalidParameterError(f"task: unknown {name!r}; known: {', '.join(TASKS)}")
