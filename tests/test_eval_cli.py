"""``consensus-eval``: JSON schema, paired seeding, statistics, files, exit codes."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
import pytest
import scipy.linalg
import scipy.stats

import consensus_env as ce
from training.evaluation import evaluate as ev

METRICS = {"final_error", "disagreement", "tracking_ise", "time_to_consensus", "control_effort", "diverged"}


def plant_matrix_by_hand(sc: ce.Scenario, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    g = sc.graph.to_networkx()
    pairs = sorted([(int(i), int(j)) for i, j in g.edges] + [(int(j), int(i)) for i, j in g.edges])
    a = -np.diag(alpha)
    for k, (i, j) in enumerate(pairs):
        a[i, j] += beta[k]
    return a


def run_main(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = ev.main([*args, "--no-progress"])
    out, err = capsys.readouterr()
    return rc, out, err


def test_json_schema_and_paired_seeding(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "out" / "eval.json"
    rc, out, _ = run_main(["--scenario", "constant", "paper-b", "--policy", "zero", "oracle", "adaptive",
                           "--seeds", "3", "--seed", "10", "--horizon", "3", "--json", str(path)], capsys)
    assert rc == 0
    doc = json.loads(path.read_text())
    assert set(doc) == {"config", "args", "results", "summary"}
    assert len(doc["results"]) == 2 * 3 * 3 and len(doc["summary"]) == 2 * 3
    for r in doc["results"]:
        assert set(r) == {"scenario", "policy", "seed", "metrics", "final_x"}
        assert set(r["metrics"]) == METRICS
        assert isinstance(r["metrics"]["diverged"], bool)
        ttc = r["metrics"]["time_to_consensus"]
        assert ttc is None or (isinstance(ttc, float) and 0 <= ttc <= 3)
    assert doc["config"]["seeds"] == [10, 11, 12] and doc["args"]["seeds"] == 3
    # paired: for each seed, zero input ends at expm(A T) x0 and the oracle at expm(-L T) x0,
    # with (x0, A) drawn independently here from that seed
    sc = ce.make_scenario("constant")
    lap = np.asarray(nx.laplacian_matrix(sc.graph.to_networkx(), nodelist=range(10)).toarray(), dtype=float)
    finals: dict[tuple[str, int], np.ndarray] = {
        (r["policy"], r["seed"]): np.array(r["final_x"])
        for r in doc["results"] if r["scenario"] == "constant"}
    for seed in (10, 11, 12):
        x0, c = sc.sample(np.random.default_rng(seed))
        a = plant_matrix_by_hand(sc, c.alpha_bar, c.beta_bar)
        np.testing.assert_allclose(finals[("zero", seed)], scipy.linalg.expm(a * 3.0) @ x0, rtol=1e-9)
        np.testing.assert_allclose(finals[("oracle", seed)], scipy.linalg.expm(-lap * 3.0) @ x0, atol=1e-12)
    assert not np.allclose(finals[("zero", 10)], finals[("zero", 11)])
    assert "constant" in out and "oracle" in out


def test_summary_is_t_interval_of_results(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "e.json"
    rc, out, _ = run_main(["--scenario", "constant", "--policy", "adaptive", "--seeds", "4", "--horizon", "2",
                           "--json", str(path)], capsys)
    assert rc == 0
    doc = json.loads(path.read_text())
    vals = np.array([r["metrics"]["tracking_ise"] for r in doc["results"]])
    lo, hi = scipy.stats.t.interval(0.95, len(vals) - 1, loc=vals.mean(), scale=scipy.stats.sem(vals))
    s = doc["summary"][0]["metrics"]["tracking_ise"]
    assert s["mean"] == pytest.approx(vals.mean(), rel=1e-12)
    assert s["ci95"] == pytest.approx([lo, hi], rel=1e-9)
    assert "±" in out


def test_default_run_is_the_paper_table(capsys: pytest.CaptureFixture[str]) -> None:
    """No arguments: the four paper cases under zero, adaptive and oracle, 20 s at dt = 0.01."""
    res = ev.run(ev.parse_args(["--no-progress"]), out=sys.stdout)
    out = capsys.readouterr().out
    for name in ("paper-a", "paper-b", "paper-c", "paper-d"):
        assert name in out
    fe = {(r["scenario"], r["policy"]): r["metrics"]["final_error"] for r in res.results}
    assert len(fe) == 12
    for case in "abcd":
        assert fe[(f"paper-{case}", "adaptive")] < 1e-3
        assert fe[(f"paper-{case}", "oracle")] < 1e-6
        assert (fe[(f"paper-{case}", "zero")] < 1e-3) == (case == "a")
    assert "n=1" in out


def test_csv_and_null_for_never_settled(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    js, cs = tmp_path / "e.json", tmp_path / "e.csv"
    rc, out, _ = run_main(["--scenario", "paper-b", "--policy", "zero", "fixed-gain", "consensus",
                           "--horizon", "5", "--json", str(js), "--csv", str(cs)], capsys)
    assert rc == 0
    rows = list(csv.DictReader(cs.open()))
    assert [r["policy"] for r in rows] == ["zero", "fixed-gain", "consensus"]
    zero = rows[0]
    assert zero["time_to_consensus"] == "inf"  # paper-b settles at 0.77, never near 0.6
    assert len(zero["final_x"].split()) == 3
    doc = json.loads(js.read_text())
    assert doc["results"][0]["metrics"]["time_to_consensus"] is None
    assert doc["summary"][0]["not_settled"] == 1
    assert doc["summary"][0]["metrics"]["time_to_consensus"]["mean"] is None
    assert "never" in out
    assert not list(tmp_path.glob(".*tmp"))  # atomic writes leave no temporary files


def test_plot_writes_pngs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    rc, _, _ = run_main(["--scenario", "paper-d", "--policy", "zero", "adaptive", "consensus",
                         "--horizon", "1", "--plot", str(tmp_path / "figs")], capsys)
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["figure1_zero.png", "figure2_adaptive.png", "figure2_estimates.png",
                     "trajectories_consensus.png"]
    for name in names:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(("args", "word"), [
    (["--scenario", "paper-z"], "scenario"),
    (["--policy", "magic"], "policy"),
    (["--policy", "nosuch:thing"], "policy"),
    (["--set", "bogus=1"], "bogus"),
    (["--set", "alpha=[1, 2"], "--set alpha"),
    (["--set", "noequals"], "--set"),
    (["--set", "amplitude=-1"], "amplitude"),
    (["--horizon", "1.005"], "horizon"),
    (["--seeds", "0"], "seeds"),
    (["--k", "(0, 0, 0)", "--policy", "adaptive"], "k"),
    (["--gamma", "-1", "--policy", "adaptive"], "gamma"),
])
def test_bad_input_exits_2_with_one_line(args: list[str], word: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_main([*args, "--horizon", "0.1"] if "--horizon" not in args else args, capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("consensus-eval: error:")
    assert word in lines[0]
    assert "Traceback" not in err and out == ""


def test_module_entry_point_exit_code_without_traceback() -> None:
    proc = subprocess.run([sys.executable, "-m", "training.evaluation.evaluate", "--scenario", "nope"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "nope" in proc.stderr


def test_in_memory_policies_run_through_the_same_path(capsys: pytest.CaptureFixture[str]) -> None:
    """evaluate() takes policies resolved already (what the trainer passes for its current model):
    a PolicyEntry's factory gets the evaluation's env-like context and its runs equal the same
    controller's under its registry name, seed for seed."""
    from baselines import FixedGainController
    from training.policies import PolicyEntry

    seen: list[Any] = []

    def factory(env: Any) -> Any:
        seen.append((env.scenario.name, env.dt, env.max_cycles))
        return FixedGainController(env, k=3.0)

    sc = [ce.make_scenario("paper-b")]
    res = ev.evaluate(sc, ["gain3", "fixed-gain"], seeds=[0, 1], horizon=1.0, dt=0.01, k=3.0,
                      policies={"gain3": PolicyEntry("gain3", factory, "controller")})
    assert seen == [("paper-b", 0.01, 100)]
    final = {(r["policy"], r["seed"]): r["final_x"] for r in res.results}
    assert final[("gain3", 0)] == final[("fixed-gain", 0)] and final[("gain3", 1)] == final[("fixed-gain", 1)]
    with pytest.raises(ev.InvalidParameterError, match="unknown 'gain3'"):
        ev.evaluate(sc, ["gain3"], seeds=[0], horizon=1.0, dt=0.01)


def test_one_policy_registry_every_prefix_in_help(capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """consensus-eval resolves through training.policies only, and its --help names every name and
    every PREFIX:PATH form."""
    from consensus_env.policies import PREFIXES
    from training import policies

    monkeypatch.setenv("COLUMNS", "2000")  # (no line wrapping inside the names)
    assert not hasattr(ev, "POLICIES") and not hasattr(ev, "register_policy_loader")
    with pytest.raises(SystemExit):
        ev.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in policies.NAMES:
        assert name in text
    for prefix in PREFIXES:
        assert f"{prefix}:PATH" in text, prefix
    assert "CONSENSUS_ENV_TORCH_THREADS" in text


def test_set_overrides_and_literals() -> None:
    from training.args import parse_overrides

    got = parse_overrides(["n_agents=12", "graph=erdos-renyi", "graph_params={'p': 0.5}", "xi=(1, 2)"])
    assert got == {"n_agents": 12, "graph": "erdos-renyi", "graph_params": {"p": 0.5}, "xi": (1, 2)}
    args = ev.parse_args(["--scenario", "constant", "--set", "n_agents=12", "--set", "graph=star"])
    (sc,) = ev.build_scenarios(args)
    assert sc.n_agents == 12 and sc.graph.max_degree == 11


# ---------------------------------------------------------------------------- saved policies are safe
class _Marker:
    """Unpickling it creates the file ``path`` (so a test sees whether anything unpickled it)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (Path(self.path),))


def _model_zip_with_payload(folder: Path, marker: Path) -> Path:
    """An SB3 PPO ``model.zip`` whose ``data`` carries a pickled payload that SB3's loader runs."""
    pytest.importorskip("stable_baselines3")
    import base64
    import pickle
    import zipfile

    from stable_baselines3 import PPO

    from consensus_env.wrappers import SharedPolicyVecEnv

    folder.mkdir(parents=True)
    model = PPO("MlpPolicy", SharedPolicyVecEnv(1, "paper-a"), n_steps=8, batch_size=8, device="cpu")
    clean = folder / "clean.zip"
    model.save(clean)
    with zipfile.ZipFile(clean) as z:
        members = {name: z.read(name) for name in z.namelist()}
    data = json.loads(members["data"])
    data["payload"] = {":type:": "<class 'object'>",
                       ":serialized:": base64.b64encode(pickle.dumps(_Marker(marker))).decode()}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(folder / "model.zip", "w") as z:
        for name, blob in members.items():
            z.writestr(name, blob)
    clean.unlink()
    return folder / "model.zip"


def test_a_model_zip_with_a_pickle_payload_is_not_run(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """consensus-eval --policy sb3:DIR on a run holding an SB3 model.zip whose payload SB3's own
    loader executes: refused in one line naming consensus-export, exit 2, and the payload never runs."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO

    marker = tmp_path / "payload-ran"
    run = tmp_path / "run"
    zip_path = _model_zip_with_payload(run / "final", marker)
    (run / "model.zip").write_bytes(zip_path.read_bytes())  # a bare model.zip at the top as well
    for spec in (f"sb3:{run}", f"sb3:{run / 'final'}", f"policy:{run}", f"sb3:{run / 'model.zip'}"):
        rc, out, err = run_main(["--scenario", "paper-a", "--policy", spec, "--horizon", "0.1"], capsys)
        assert rc == 2 and out == "", spec
        assert len(err.strip().splitlines()) == 1 and "consensus-export sb3" in err, (spec, err)
        assert not marker.exists()
    rc, _, err = run_main(["--task", "Ring10-v1", "--policy", f"sb3:{run}", "--seeds", "1"], capsys)
    assert rc == 2 and "consensus-export sb3" in err and not marker.exists()
    # the control: SB3's own loader does run it (the payload is live)
    try:
        PPO.load(zip_path, device="cpu")
    except Exception:  # (the payload is not a valid SB3 attribute; it has run by then)
        pass
    assert marker.exists()


def test_a_task_policy_is_refused_under_another_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    """A Ring10-v1 policy (scale-free observations, u = min(10 s_i, u_max) a) under --scenario: refused
    in one line naming the difference; under its task it is scored; under another task refused."""
    from consensus_env.benchmark import get_task
    from consensus_env.envs.batched import BatchedConsensusEnv
    from consensus_env.policies import NetworkSpec, PolicySpec, env_observation_spec, save_policy
    from consensus_env.policies.network import weight_shapes

    task = get_task("Ring10-v1")
    obs = env_observation_spec(BatchedConsensusEnv(**task.make_env_kwargs("learner")))
    net = NetworkSpec(pre=(8,))
    rng = np.random.default_rng(0)
    weights = {k: 0.1 * rng.standard_normal(s) for k, s in weight_shapes(net, obs.size).items()}
    path = save_policy(tmp_path / "ring", PolicySpec(network=net, observation=obs, task=task.id,
                                                     definition_hash=task.definition_hash()), weights)
    spec = f"policy:{path}"
    rc, _, err = run_main(["--scenario", "constant", "--policy", spec, "--horizon", "0.1"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "trained on task Ring10-v1" in err and "--task Ring10-v1" in err
    rc, out, _ = run_main(["--task", "Ring10-v1", "--policy", spec, "--seeds", "2"], capsys)
    assert rc == 0 and spec in out
    rc, _, err = run_main(["--task", "Ring10Sat-v1", "--policy", spec, "--seeds", "2"], capsys)
    assert rc == 2 and "Ring10-v1" in err and "Ring10Sat-v1" in err
    # a task policy with plain observations (Ring10Sat-v2), whose layout a scenario can match, is refused too
    sat = get_task("Ring10Sat-v2")
    obs = env_observation_spec(BatchedConsensusEnv(**sat.make_env_kwargs("learner")))
    assert not obs.scale_free
    weights = {k: 0.1 * rng.standard_normal(s) for k, s in weight_shapes(net, obs.size).items()}
    path = save_policy(tmp_path / "sat", PolicySpec(network=net, observation=obs, task=sat.id,
                                                    definition_hash=sat.definition_hash()), weights)
    rc, _, err = run_main(["--scenario", "constant", "--set", "u_max=1.0", "--policy", f"policy:{path}",
                           "--horizon", "0.1"], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "--task Ring10Sat-v2" in err


# ---------------------------------------------------------------------------- --task
def _j_zero_by_hand(task_id: str, seed: int) -> float:
    """J of zero input on one instance of a constant-coefficient task, independently: the instance
    from the scenario's generator, x(t_k) = expm(A k dt) x0, the metric written out."""
    from conftest import dense_plant

    from consensus_env.benchmark import get_task

    task = get_task(task_id)
    sc = task.build_scenario()
    x0, c = sc.sample(np.random.default_rng(seed))
    step = scipy.linalg.expm(dense_plant(sc.graph.to_networkx(), c.alpha_bar, c.beta_bar) * task.dt)
    s0 = np.sqrt(np.mean((x0 - x0.mean()) ** 2))
    x, terms = x0, []
    for _ in range(task.max_cycles):
        x = step @ x
        terms.append(np.log10(1e-4 + min(np.sqrt(np.mean((x - x0.mean()) ** 2)) / s0, 1e3)))
    return float(np.mean(terms))


def test_task_mode_returns_per_run_results_and_honours_seeds(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """consensus-eval --task: one result per (case, policy, seed) with J and the secondary metrics,
    the seeds --seed/--seeds ask for (inside the test range), S = 0 for zero and 1 for adaptive-tuned,
    and the output says what it scored; J of zero input matches a computation by hand."""
    js, cs = tmp_path / "t.json", tmp_path / "t.csv"
    rc, out, _ = run_main(["--task", "Ring10-v1", "--seeds", "3", "--seed", "2000005", "--policy", "zero",
                           "adaptive-tuned", "--json", str(js), "--csv", str(cs)], capsys)
    assert rc == 0
    assert "Ring10-v1: the task's own scenario, 3 test seeds 2000005..2000007" in out
    doc = json.loads(js.read_text())
    assert [(r["policy"], r["seed"]) for r in doc["results"]] == [
        (p, s) for p in ("zero", "adaptive-tuned") for s in (2000005, 2000006, 2000007)]
    for r in doc["results"]:
        assert r["task"] == "Ring10-v1" and r["case"] is None
        assert set(r["metrics"]) == {"J", "final_error", "ise", "effort", "peak_input", "diverged",
                                     "episode_return"}
        assert r["metrics"]["episode_return"] == pytest.approx(-200 * r["metrics"]["J"], rel=1e-9)
    for r in doc["results"]:
        if r["policy"] == "zero" and not r["metrics"]["diverged"]:
            assert r["metrics"]["J"] == pytest.approx(_j_zero_by_hand("Ring10-v1", r["seed"]), abs=1e-9)
    s = {row["policy"]: row["S"] for row in doc["summary"]}
    assert s["zero"] == pytest.approx(0.0, abs=1e-12) and s["adaptive-tuned"] == pytest.approx(1.0, abs=1e-12)
    rows = list(csv.DictReader(cs.open()))
    assert len(rows) == 6 and {r["seed"] for r in rows} == {"2000005", "2000006", "2000007"}
    assert float(rows[0]["J"]) == pytest.approx(doc["results"][0]["metrics"]["J"], rel=1e-12)


@pytest.mark.parametrize(("argv", "words"), [
    (["--seed", "0"], ("seed", "2000000..2000063")),
    (["--seed", "2000063", "--seeds", "2"], ("seeds", "at most 1")),
    (["--seeds", "65"], ("seeds", "at most 64")),
    (["--scenario", "constant"], ("--scenario", "apply to --scenario only")),
    (["--horizon", "3"], ("--horizon",)),
    (["--policy", "nope"], ("policy", "unknown 'nope'")),
])
def test_task_mode_refuses_what_it_cannot_honour(argv: list[str], words: tuple[str, ...],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_main(["--task", "Ring10-v1", *argv], capsys)
    assert rc == 2 and out == ""
    (line,) = err.strip().splitlines()
    for w in words:
        assert w in line, (w, line)


def test_task_mode_scores_every_test_case_of_a_generalisation_task(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A generalisation task: its own scenario and every test case, on the same seeds; its first
    test case is the training distribution, so its runs equal the task's own."""
    from consensus_env.benchmark import get_task

    js = tmp_path / "g.json"
    rc, out, _ = run_main(["--task", "SplitLinks-v1", "--seeds", "2", "--policy", "zero", "adaptive",
                           "--json", str(js)], capsys)
    assert rc == 0
    labels = [c.label for c in get_task("SplitLinks-v1").test_cases]
    for label in labels:
        assert f"SplitLinks-v1/{label}: test case {label}, 2 test seeds" in out
    doc = json.loads(js.read_text())
    assert [c["case"] for c in doc["cases"]] == [None, *labels]
    assert len(doc["results"]) == (1 + len(labels)) * 2 * 2
    by = {(r["case"], r["policy"], r["seed"]): r["metrics"] for r in doc["results"]}
    for (case, policy, seed), m in by.items():
        if case == "mild":
            assert m == by[(None, policy, seed)]
    assert by[("none", "zero", 2000000)] != by[("mild", "zero", 2000000)]


def test_test_case_seeds_stay_within_the_cases_count() -> None:
    from consensus_env.benchmark import get_task
    from training.evaluation.tasks import case_seeds, task_seeds

    task = get_task("SmallWorldScale-v2")
    seeds = task_seeds(task, "test", 3, 2000006)
    assert seeds == [2000006, 2000007, 2000008]
    assert case_seeds(task, "n20", seeds) == seeds
    assert case_seeds(task, "n10000", seeds) == [2000006, 2000007]  # its first 8 test seeds only
    assert case_seeds(task, "n10000", task_seeds(task, "test", 2, 2000030)) == []


def test_task_mode_takes_policies_resolved_already() -> None:
    """evaluate_task runs an in-memory entry (a controller of one's own) through the same path: its
    episodes equal the same controller's under its registry name, and the references run once."""
    from baselines import FixedGainController
    from consensus_env.benchmark import get_task
    from training.evaluation.tasks import evaluate_task
    from training.policies import PolicyEntry

    task = get_task("Ring10-v1")
    mine = PolicyEntry("k7", lambda env: FixedGainController(env, k=7.0), "controller")
    ev = evaluate_task(task, ["k7", "fixed-gain"], seeds=task.seeds("test", 2), k=7.0, policies={"k7": mine})
    (case,) = ev.cases
    assert set(case.scores) == {"zero", "adaptive-tuned", "k7", "fixed-gain"}
    np.testing.assert_array_equal(case.scores["k7"].primary, case.scores["fixed-gain"].primary)
    assert [r["policy"] for r in ev.rows()] == ["k7", "fixed-gain"]
