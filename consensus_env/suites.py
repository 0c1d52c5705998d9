"""The generalisation suite: named train / test splits for learned policies.

A :class:`Split` trains on one distribution (its *train side*: one registered scenario and
overrides) and tests on several others (its *test side*: larger ``n``, other graph families,
harsher link failures, wider coefficient ranges, time variation or imperfect information unseen
in training). Every test side starts with the training distribution itself, so a table shows
the generalisation gap next to the in-distribution result.

* ``consensus-eval --suite NAME [--side train|test|both]`` evaluates any set of policies on a
  split with paired seeds (every policy and every case sees the instances of the same seeds)
  and prints the table, one row per (case, policy); cases are labelled ``NAME/train`` and
  ``NAME/test:CASE``. ``--set KEY=VALUE`` overrides apply on top of every case.
* ``consensus-train --suite NAME`` trains on :func:`train_side` (``--max-degree`` defaults to
  the split's :attr:`Split.max_degree`, so the learned policy can act on every test graph).

``python -m consensus_env.suites`` prints the splits.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from consensus_env.errors import InvalidParameterError
from consensus_env.links import alternating_schedule
from consensus_env.scenarios import Scenario, make_scenario

SIDES: tuple[str, ...] = ("train", "test", "both")


@dataclass(frozen=True)
class Case:
    """One scenario of a split: a registered scenario name and overrides. ``schedule_groups > 0``
    adds ``link_model="schedule"`` with the :func:`alternating_schedule` of the case's graph."""

    label: str
    scenario: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    schedule_groups: int = 0

    def build(self, extra: Mapping[str, Any] | None = None, *, name: str | None = None) -> Scenario:
        """The :class:`Scenario` (named ``name`` if given) with ``extra`` overrides on top."""
        ov = {**self.overrides, **(extra or {})}
        sc = make_scenario(self.scenario, **ov)
        if self.schedule_groups and "link_schedule" not in ov:
            sc = sc.replace(link_model="schedule", link_schedule=alternating_schedule(sc.graph,
                                                                                      self.schedule_groups))
        return dataclasses.replace(sc, name=name) if name is not None else sc


def _case(label: str, scenario: str = "constant", schedule_groups: int = 0, **overrides: Any) -> Case:
    return Case(label=label, scenario=scenario, overrides=overrides, schedule_groups=schedule_groups)


@dataclass(frozen=True)
class Split:
    """A named split: ``train`` (one case) and ``test`` (several, the first the training
    distribution itself)."""

    name: str
    description: str
    train: Case
    test: tuple[Case, ...]

    def cases(self, side: str = "both") -> list[tuple[str, Case]]:
        """``(label, case)`` of a side: ``"train"``, ``"test"`` or ``"both"``."""
        if side not in SIDES:
            raise InvalidParameterError(f"side: must be one of {list(SIDES)}, got {side!r}")
        out: list[tuple[str, Case]] = []
        if side in ("train", "both"):
            out.append((f"{self.name}/train", self.train))
        if side in ("test", "both"):
            out.extend((f"{self.name}/test:{c.label}", c) for c in self.test)
        return out

    def scenarios(self, side: str = "both", extra: Mapping[str, Any] | None = None) -> list[Scenario]:
        """The scenarios of a side, each named by its label, ``extra`` overrides on top."""
        return [case.build(extra, name=label) for label, case in self.cases(side)]

    @cached_property
    def max_degree(self) -> int:
        """The largest maximum degree over all cases' graphs: train with ``--max-degree`` this."""
        return max(sc.graph.max_degree for sc in self.scenarios("both"))


_BASE: dict[str, Any] = {"graph": "small-world", "n_agents": 20}
_MILD: dict[str, Any] = {"link_model": "markov", "link_mean_up": 5.0, "link_mean_down": 0.5}

SPLITS: dict[str, Split] = {s.name: s for s in (
    Split("size", "train on a 20-agent small-world graph; test on 50 and 100 agents (other graphs)",
          _case("sw20", **_BASE),
          (_case("sw20", **_BASE),
           _case("sw50", graph="small-world", n_agents=50, graph_seed=1),
           _case("sw100", graph="small-world", n_agents=100, graph_seed=2))),
    Split("family", "train on a 20-agent small-world graph; test on other families of 20 agents",
          _case("sw20", **_BASE),
          (_case("sw20", **_BASE),
           _case("ring20", graph="ring", n_agents=20),
           _case("grid20", graph="grid", n_agents=20),
           _case("er20", graph="erdos-renyi", n_agents=20, graph_seed=1),
           _case("sf20", graph="scale-free", n_agents=20, graph_seed=1))),
    Split("links", "train under mild Markov link failures (mean up 5 s, down 0.5 s); test without, "
                   "under harsher Markov and Bernoulli failures, and under switching between two halves "
                   "of the edges and between three thirds (each third disconnected, jointly connected)",
          _case("mild", **_BASE, **_MILD),
          (_case("mild", **_BASE, **_MILD),
           _case("none", **_BASE),
           _case("markov-harsh", **_BASE, link_model="markov", link_mean_up=1.0, link_mean_down=1.0),
           _case("bernoulli-0.2", **_BASE, link_model="bernoulli", link_drop_prob=0.2),
           _case("schedule-halves", **_BASE, schedule_groups=2, link_schedule_period=0.5),
           _case("schedule-thirds", **_BASE, schedule_groups=3, link_schedule_period=0.5))),
    Split("coefficients", "train with coefficients in (0.5, 1.5); test with wider ranges and "
                          "antagonistic edges",
          _case("base", **_BASE),
          (_case("base", **_BASE),
           _case("wide", **_BASE, alpha_range=(0.25, 2.0), beta_range=(0.25, 2.0)),
           _case("wider", **_BASE, alpha_range=(0.1, 3.0), beta_range=(0.1, 3.0)),
           _case("antagonistic", **_BASE, antagonistic_fraction=0.3))),
    Split("time-variation", "train with constant coefficients; test with time-varying ones",
          _case("constant", **_BASE),
          (_case("constant", **_BASE),
           _case("sin-0.2", **_BASE, variation="sinusoidal", amplitude=0.2, frequency=1.0),
           _case("sin-0.5-fast", **_BASE, variation="sinusoidal", amplitude=0.5, frequency=3.0),
           _case("smooth-random", **_BASE, variation="smooth-random", amplitude=0.3, frequency=2.0))),
    Split("information", "train with exact neighbour values; test with noise, delay and quantisation",
          _case("exact", **_BASE),
          (_case("exact", **_BASE),
           _case("noise-0.01", **_BASE, obs_noise_std=0.01, own_noise_std=0.01),
           _case("noise-0.05", **_BASE, obs_noise_std=0.05),
           _case("delay-2", **_BASE, delay_steps=2),
           _case("delay-5", **_BASE, delay_steps=5),
           _case("quant-0.05", **_BASE, quantisation_step=0.05),
           _case("all", **_BASE, obs_noise_std=0.02, delay_steps=2, quantisation_step=0.02,
                 link_model="markov", link_mean_up=2.0, link_mean_down=0.5))),
    Split("ci-smoke", "reduced split for CI: train on a 6-agent ring; test on a 10-agent ring under "
                      "link failures, noise, delay and quantisation",
          _case("ring6", graph="ring", n_agents=6),
          (_case("ring6", graph="ring", n_agents=6),
           _case("ring10-markov-noisy", graph="ring", n_agents=10, link_model="markov", link_mean_up=0.2,
                 link_mean_down=0.1, obs_noise_std=0.01, delay_steps=1, quantisation_step=0.01),
           _case("ring6-schedule", graph="ring", n_agents=6, schedule_groups=2,
                 link_schedule_period=0.1))),
)}


def list_splits() -> list[str]:
    """Names accepted by :func:`get_split`."""
    return list(SPLITS)


def get_split(name: str) -> Split:
    """The split named ``name``."""
    try:
        return SPLITS[name]
    except (KeyError, TypeError):
        raise InvalidParameterError(f"suite: unknown split {name!r}; known: {list_splits()}") from None


def train_side(name: str) -> tuple[str, dict[str, Any]]:
    """``(scenario name, overrides)`` of a split's training distribution (what
    ``consensus-train --suite NAME`` trains on)."""
    case = get_split(name).train
    return case.scenario, dict(case.overrides)


def test_side(name: str) -> list[tuple[str, Scenario]]:
    """``(label, Scenario)`` of a split's test cases."""
    split = get_split(name)
    return [(label, case.build(name=label)) for label, case in split.cases("test")]


def override_strings(overrides: Mapping[str, Any]) -> list[str]:
    """``KEY=VALUE`` strings (``repr`` values) that ``--set`` parses back to ``overrides``."""
    return [f"{k}={v!r}" for k, v in overrides.items()]


def describe(names: Sequence[str] | None = None) -> str:
    """A text listing of the splits and their cases."""
    lines: list[str] = []
    for name in names or list_splits():
        s = get_split(name)
        lines.append(f"{s.name}: {s.description} (max degree {s.max_degree})")
        for label, case in s.cases("both"):
            ov = ", ".join(f"{k}={v!r}" for k, v in case.overrides.items())
            sched = (f", schedule of {case.schedule_groups} alternating subgraphs" if case.schedule_groups
                     else "")
            lines.append(f"  {label}: {case.scenario}({ov}{sched})")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    print(describe())
