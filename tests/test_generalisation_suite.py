"""The generalisation suite: every split builds, ``consensus-eval --suite`` runs end to end in a
reduced size with paired seeds, and ``consensus-train --suite`` trains on the training side."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from consensus_env import suites
from consensus_env.errors import InvalidParameterError
from consensus_env.scenarios import make_scenario
from consensus_env.simulate import simulate
from training.evaluation import evaluate as ev


@pytest.mark.parametrize("name", suites.list_splits())
def test_every_split_builds_and_its_train_side_is_a_scenario_and_overrides(name: str) -> None:
    split = suites.get_split(name)
    scen_name, overrides = suites.train_side(name)
    train = make_scenario(scen_name, **overrides)
    # what --set KEY=VALUE strings give back (how consensus-train receives the training side)
    assert make_scenario(scen_name, **ev.parse_overrides(suites.override_strings(overrides))) == train
    built = split.scenarios("both")
    labels = [sc.name for sc in built]
    assert len(set(labels)) == len(labels) and labels[0] == f"{name}/train"
    assert dataclasses.replace(built[0], name=train.name) == train  # same distribution, other name
    first_test = dict(suites.test_side(name))[f"{name}/test:{split.test[0].label}"]
    assert first_test == built[1] and dataclasses.replace(first_test, name=train.name) == train
    assert split.max_degree == max(sc.graph.max_degree for sc in built)
    assert len(split.test) >= 3


def test_schedule_cases_switch_between_subgraphs_of_the_designed_graph() -> None:
    sc = dict(suites.test_side("links"))["links/test:schedule-halves"]
    assert sc.link_model == "schedule" and sc.link_schedule is not None and len(sc.link_schedule) == 2
    union = {e for g in sc.link_schedule for e in g}
    assert union == {tuple(e) for e in sc.graph.edges.tolist()}
    traj = simulate(sc, None, horizon=1.0, dt=0.05, seed=0)
    assert traj.links is not None and set(np.round(traj.links["up_fraction"], 6)) == {
        round(len(g) / sc.graph.m, 6) for g in sc.link_schedule}


def test_unknown_split_and_side() -> None:
    with pytest.raises(InvalidParameterError, match="suite"):
        suites.get_split("nope")
    with pytest.raises(InvalidParameterError, match="side"):
        suites.get_split("size").cases("middle")


def test_consensus_eval_suite_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "suite.json"
    rc = ev.main(["--suite", "ci-smoke", "--policy", "zero", "adaptive", "--seeds", "2", "--seed", "4",
                  "--horizon", "0.3", "--json", str(path), "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0
    labels = [label for label, _ in suites.get_split("ci-smoke").cases("both")]
    for label in labels:
        assert label in out
    assert "connected" in out and "mean_lambda2" in out
    doc = json.loads(path.read_text())
    assert len(doc["results"]) == len(labels) * 2 * 2
    assert {r["seed"] for r in doc["results"]} == {4, 5}  # paired seeds: the same for every case
    markov = [r for r in doc["results"] if r["scenario"].endswith("ring10-markov-noisy")]
    assert markov and all(0 <= r["metrics"]["link_connected_fraction"] <= 1 for r in markov)
    plain = [r for r in doc["results"] if r["scenario"] == "ci-smoke/train"]
    assert all("link_connected_fraction" not in r["metrics"] for r in plain)
    # paired across the sides: the train case and the in-distribution test case draw the same
    # instances from the same seeds, so the zero input ends at the same states
    final = {(r["scenario"], r["policy"], r["seed"]): r["final_x"] for r in doc["results"]}
    for seed in (4, 5):
        assert final[("ci-smoke/train", "zero", seed)] == final[("ci-smoke/test:ring6", "zero", seed)]
    assert final[("ci-smoke/train", "zero", 4)] != final[("ci-smoke/train", "zero", 5)]
    rc = ev.main(["--suite", "ci-smoke", "--side", "test", "--policy", "zero", "--horizon", "0.1",
                  "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "ci-smoke/train" not in out and "ci-smoke/test:ring6" in out
    assert ev.main(["--suite", "nope", "--no-progress"]) == 2
    assert "unknown split" in capsys.readouterr().err


def test_consensus_train_suite_trains_on_the_training_side() -> None:
    from training import train

    args = train.parse_args(["--suite", "links", "--timesteps", "100"])
    scen_name, overrides = suites.train_side("links")
    assert args.scenario == scen_name
    assert train.train_scenario(args) == make_scenario(scen_name, **overrides)
    assert args.max_degree == suites.get_split("links").max_degree
    given = train.parse_args(["--suite", "links", "--max-degree", "9", "--set", "n_agents=12"])
    assert given.max_degree == 9 and train.train_scenario(given).n_agents == 12
    with pytest.raises(InvalidParameterError, match="suite"):
        train.parse_args(["--suite", "nope"])
