"""SB3Policy: the trained-model controller reproduces the training pipeline exactly, and fails
clearly on missing, corrupted or incompatible models.

The reference for every equivalence test is SB3 itself: the model's ``predict`` on the
observations produced by the training VecEnv stack (SharedPolicyVecEnv -> VecNormalize ->
VecFrameStack, or the centralised vector env), never SB3Policy's own output.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import consensus_env
from baselines import make_context
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import make_scenario
from consensus_env.wrappers import SharedPolicyVecEnv
from training.evaluation import evaluate
from training.sb3_policy import (
    Normalizer,
    ObsLayout,
    SB3Policy,
    load_sb3_policy,
    repad,
    save_bundle,
)
from training.train import TrainArgs, make_model, make_vec_env, obs_layout, train_scenario

RANDOM_PAPER = ["alpha=None", "beta=None", "x0=None"]


def _args(**kw: Any) -> TrainArgs:
    base: dict[str, Any] = {"algo": "ppo", "scenario": "paper-a", "set": RANDOM_PAPER, "dt": 0.05,
                            "max_cycles": 12, "num_envs": 2, "n_steps": 16, "net_arch": "16",
                            "tensorboard": False, "progress_bar": False, "out": "/nonexistent-unused"}
    base.update(kw)
    return TrainArgs(**base)


def _warm_normalizer(venv: Any, vn: Any, steps: int = 40) -> None:
    """Give VecNormalize non-trivial statistics, then freeze them."""
    rng = np.random.default_rng(0)
    venv.seed(123)
    venv.reset()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape)).astype(np.float32))
    vn.training = False
    assert np.any(np.abs(vn.obs_rms.mean) > 1e-3)


def _rollout_pair(args: TrainArgs, steps: int, raw_kwargs: dict[str, Any]) -> tuple[list[Any], list[Any]]:
    """Actions of the model on the training stack, and of SB3Policy on a raw env (same seed)."""
    sc = train_scenario(args)
    venv, vn, base = make_vec_env(args, sc)
    model = make_model(args, venv)
    _warm_normalizer(venv, vn)
    raw = SharedPolicyVecEnv(num_envs=args.num_envs, scenario=sc, dt=args.dt, max_cycles=args.max_cycles,
                             **raw_kwargs)
    policy = SB3Policy.from_model(model, args.algo, obs_layout(args, base), Normalizer.from_vec_normalize(vn),
                                  raw)
    venv.seed(7)
    raw.seed(7)
    obs = venv.reset()
    robs = raw.reset()
    starts = np.ones(venv.num_envs, dtype=bool)
    state = None
    ref, got = [], []
    for _ in range(steps):
        if args.algo == "recurrent-ppo":
            a, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        else:
            a, _ = model.predict(obs, deterministic=True)
        g, _ = policy.predict(robs, episode_start=starts)
        ref.append(np.clip(a, -1, 1))
        got.append(g)
        obs, _, dones, _ = venv.step(a)
        robs, _, rdones, _ = raw.step(g)
        np.testing.assert_array_equal(dones, rdones)
        starts = dones
    return ref, got


@pytest.mark.parametrize("raw_kwargs", [{}, {"prev_action": True, "time_feature": True}])
def test_policy_reproduces_training_pipeline(raw_kwargs: dict[str, Any]) -> None:
    """prev_action + time feature + 3-frame history + VecNormalize, across an autoreset: the
    features are reconstructed when the env lacks them and read from the env when it has them."""
    args = _args(prev_action=True, time_feature=True, history=3)
    ref, got = _rollout_pair(args, steps=30, raw_kwargs=raw_kwargs)  # 30 > 2 episodes of 12
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(ref), atol=1e-5)
    assert np.std(np.concatenate(ref)) > 1e-3  # a non-trivial policy


def test_recurrent_policy_keeps_lstm_state() -> None:
    args = _args(algo="recurrent-ppo", prev_action=True)
    ref, got = _rollout_pair(args, steps=26, raw_kwargs={})
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(ref), atol=1e-5)


def test_centralized_policy_matches_vector_env() -> None:
    args = _args(centralized=True, history=2, time_feature=True)
    sc = train_scenario(args)
    venv, vn, base = make_vec_env(args, sc)
    model = make_model(args, venv)
    _warm_normalizer(venv, vn)
    raw = SharedPolicyVecEnv(num_envs=args.num_envs, scenario=sc, dt=args.dt, max_cycles=args.max_cycles)
    norm = Normalizer.from_vec_normalize(vn)
    policy = SB3Policy.from_model(model, "ppo", obs_layout(args, base), norm, raw)
    venv.seed(3)
    raw.seed(3)
    obs, robs = venv.reset(), raw.reset()
    starts = np.ones(raw.num_envs, dtype=bool)
    for _ in range(20):
        a, _ = model.predict(obs, deterministic=True)  # (B, n)
        g, _ = policy.predict(robs, episode_start=starts)  # (B * n, 1)
        np.testing.assert_allclose(g.reshape(a.shape), np.clip(a, -1, 1), atol=1e-5)
        obs, _, dones, _ = venv.step(a)
        robs, _, starts, _ = raw.step(g)
        np.testing.assert_array_equal(np.repeat(dones, sc.n_agents), starts)


def test_repad_by_hand() -> None:
    """A 3-agent line (D = 2) re-laid to 4 slots: live slots keep their values, extra slots 0."""
    g = make_scenario("paper-a").graph
    lo = LocalObservation(g, dtype=np.float64)
    x = np.array([[0.2, 0.4, 1.2]])
    r = np.array([[0.3, 0.5, 0.7]])
    out = repad(lo.build(x, r)[0], lo, 4)
    # agent 1 (middle) has neighbours 0 and 2; agent 0 only neighbour 1
    #                        x    r    e    x_nbr (4)      r_nbr (4)      mask (4)
    np.testing.assert_allclose(out[1], [0.4, 0.5, -0.1, 0.2, 1.2, 0, 0, 0.3, 0.7, 0, 0, 1, 1, 0, 0],
                               atol=1e-7)
    np.testing.assert_allclose(out[0], [0.2, 0.3, -0.1, 0.4, 0, 0, 0, 0.5, 0, 0, 0, 1, 0, 0, 0],
                               atol=1e-7)
    with pytest.raises(InvalidParameterError, match="maximum degree 2"):
        repad(lo.build(x, r)[0], lo, 1)


# ---------------------------------------------------------------------------- bundles on disk
@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    args = _args()
    venv, vn, base = make_vec_env(args, train_scenario(args))
    model = make_model(args, venv)
    path = tmp_path_factory.mktemp("bundle") / "final"
    save_bundle(path, model=model, algo="ppo", layout=obs_layout(args, base),
                normalizer=Normalizer.from_vec_normalize(vn), info={"dt": 0.05})
    return path


def _ctx(name: str = "paper-a", **ov: Any) -> Any:
    return make_context(make_scenario(name, **ov), dt=0.05, max_cycles=20)


def test_bundle_loads_and_acts_on_pettingzoo_dicts(bundle: Path) -> None:
    env = consensus_env.parallel_env("paper-a", dt=0.05, max_cycles=5)
    policy = load_sb3_policy(f"sb3:{bundle}", env)
    twin = SB3Policy(bundle.parent, env)  # the run directory resolves to its final/
    obs, _ = env.reset(seed=0)
    for _ in range(4):
        actions = policy.act(obs)
        stacked = np.stack([obs[a] for a in env.possible_agents])
        expected, _ = twin.predict(stacked)
        assert set(actions) == set(env.possible_agents)
        for i, a in enumerate(env.possible_agents):
            assert actions[a].shape == (1,) and actions[a].dtype == np.float32
            np.testing.assert_allclose(actions[a], expected[i], atol=1e-6)
        obs, *_ = env.step(actions)


def test_bundle_through_consensus_eval(bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    rc = evaluate.main(["--scenario", "paper-a", "paper-b", "--policy", f"sb3:{bundle}", "zero",
                        "--seeds", "2", "--horizon", "1.0", "--dt", "0.05", "--json", str(out),
                        "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert {r["policy"] for r in res["results"]} == {f"sb3:{bundle}", "zero"}


def test_missing_and_not_a_bundle(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameterError, match="no such file"):
        SB3Policy(tmp_path / "nope", _ctx())
    with pytest.raises(InvalidParameterError, match="not a policy bundle"):
        SB3Policy(tmp_path, _ctx())
    with pytest.raises(InvalidParameterError, match="needs a path"):
        load_sb3_policy("sb3:", _ctx())


def _copy(bundle: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(bundle, dst)
    return dst


def test_corrupted_model_file(bundle: Path, tmp_path: Path) -> None:
    garbage = _copy(bundle, tmp_path / "garbage")
    (garbage / "model.zip").write_bytes(b"this is not a zip archive at all")
    with pytest.raises(InvalidParameterError, match="not an SB3 model"):
        SB3Policy(garbage, _ctx())
    truncated = _copy(bundle, tmp_path / "truncated")
    data = (bundle / "model.zip").read_bytes()
    (truncated / "model.zip").write_bytes(data[: len(data) // 2])
    with pytest.raises(InvalidParameterError, match="policy: "):
        SB3Policy(truncated, _ctx())
    # a valid zip without SB3's content
    empty = _copy(bundle, tmp_path / "empty")
    with zipfile.ZipFile(empty / "model.zip", "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(InvalidParameterError, match="cannot load"):
        SB3Policy(empty, _ctx())
    # policy.json unreadable
    badjson = _copy(bundle, tmp_path / "badjson")
    (badjson / "policy.json").write_text("{not json")
    with pytest.raises(InvalidParameterError, match=r"policy\.json"):
        SB3Policy(badjson, _ctx())


def test_incompatible_models(bundle: Path, tmp_path: Path) -> None:
    wrong_layout = _copy(bundle, tmp_path / "layout")
    meta = json.loads((wrong_layout / "policy.json").read_text())
    meta["layout"]["max_degree"] = 5
    (wrong_layout / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidParameterError, match="incompatible model"):
        SB3Policy(wrong_layout, _ctx())
    wrong_algo = _copy(bundle, tmp_path / "algo")
    meta = json.loads((wrong_algo / "policy.json").read_text())
    meta["algo"] = "sac"
    (wrong_algo / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(InvalidParameterError, match="cannot load"):
        SB3Policy(wrong_algo, _ctx())
    # a graph whose maximum degree exceeds the model's 2 slots
    with pytest.raises(InvalidParameterError, match="maximum degree"):
        SB3Policy(bundle, _ctx("constant", graph="star", n_agents=5))
    # wrong observation width at predict time
    policy = SB3Policy(bundle, _ctx())
    with pytest.raises(InvalidParameterError, match="expected shape"):
        policy.predict(np.zeros((3, 4)))
    with pytest.raises(InvalidParameterError, match="NaN"):
        policy.predict(np.full((3, policy.observation_builder.size), np.nan))


def test_layout_sizes() -> None:
    lay = ObsLayout(max_degree=2, prev_action=True, time_feature=True, frame_stack=3)
    assert lay.frame_size == 3 + 6 + 2
    assert lay.obs_size == 33
    assert ObsLayout(max_degree=2, centralized=True, n_agents=3).obs_size == 27
    with pytest.raises(InvalidParameterError, match="layout"):
        ObsLayout.from_dict({"prev_action": True})
