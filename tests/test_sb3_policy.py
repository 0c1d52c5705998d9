"""SB3 runs as saved policies: the exported policy, bound to a raw env, reproduces the training
pipeline exactly; SB3 bundles are read only by ``consensus-export``.

The reference for every equivalence test is SB3 itself: the model's ``predict`` on the observations
produced by the training VecEnv stack (SharedPolicyVecEnv -> [pad neighbours] -> VecNormalize ->
VecFrameStack, or the centralised vector env), never the saved policy's own output.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import consensus_env
from consensus_env.errors import InvalidParameterError
from consensus_env.policies import SavedPolicy, load_policy
from consensus_env.scenarios import make_scenario
from consensus_env.wrappers import SharedPolicyVecEnv
from training import export
from training.evaluation import evaluate
from training.sb3_policy import Normalizer, ObsLayout, load_sb3_policy, save_bundle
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


def _saved(args: TrainArgs, model: Any, base: Any, vn: Any) -> SavedPolicy:
    observation = obs_layout(args, base).observation()
    return SavedPolicy(*export.from_sb3(model, observation=observation, vec_normalize=vn))


def _rollout_pair(args: TrainArgs, steps: int, raw_kwargs: dict[str, Any],
                  scenario: Any = None) -> tuple[list[Any], list[Any]]:
    """Actions of the model on the training stack, and of the exported policy bound to a raw env
    (same seed, the raw env's own observation layout)."""
    sc = train_scenario(args)
    venv, vn, base = make_vec_env(args, sc)
    model = make_model(args, venv)
    _warm_normalizer(venv, vn)
    raw = SharedPolicyVecEnv(num_envs=args.num_envs, scenario=scenario or sc, dt=args.dt,
                             max_cycles=args.max_cycles, **raw_kwargs)
    policy = _saved(args, model, base, vn).bind(raw)
    venv.seed(7)
    raw.seed(7)
    obs = venv.reset()
    robs = raw.reset()
    starts = np.ones(venv.num_envs, dtype=bool)
    rstarts = np.ones(raw.num_envs, dtype=bool)
    state = None
    ref, got = [], []
    for _ in range(steps):
        if args.algo == "recurrent-ppo":
            a, state = model.predict(obs, state=state, episode_start=starts, deterministic=True)
        else:
            a, _ = model.predict(obs, deterministic=True)
        g, _ = policy.predict(robs, episode_start=rstarts)
        ref.append(np.clip(a, -1, 1))
        got.append(g)
        obs, _, dones, _ = venv.step(a)
        robs, _, rdones, _ = raw.step(g)
        starts, rstarts = dones, rdones
    return ref, got


def test_policy_reproduces_training_pipeline() -> None:
    """prev_action + time feature + 3-frame history + VecNormalize, across an autoreset."""
    args = _args(prev_action=True, time_feature=True, history=3)
    ref, got = _rollout_pair(args, steps=30, raw_kwargs={"prev_action": True, "time_feature": True})
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(ref), atol=1e-5)
    assert np.std(np.concatenate(ref)) > 1e-3  # a non-trivial policy


def test_policy_is_refused_by_an_env_without_its_features() -> None:
    args = _args(prev_action=True, time_feature=True)
    venv, vn, base = make_vec_env(args, train_scenario(args))
    saved = _saved(args, make_model(args, venv), base, vn)
    raw = SharedPolicyVecEnv(num_envs=2, scenario=train_scenario(args), dt=0.05, max_cycles=12)
    with pytest.raises(InvalidParameterError, match="prev_action=True"):
        saved.bind(raw)


def test_recurrent_policy_keeps_lstm_state() -> None:
    args = _args(algo="recurrent-ppo", prev_action=True)
    ref, got = _rollout_pair(args, steps=26, raw_kwargs={"prev_action": True})
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(ref), atol=1e-5)


def test_max_degree_padding_transfers_to_the_training_graph() -> None:
    """A model trained with --max-degree 4 (padded slots) acts on the raw 3-agent line (D = 2)
    through the env's own slices, as the training stack's padding wrapper."""
    args = _args(max_degree=4, prev_action=True)
    ref, got = _rollout_pair(args, steps=20, raw_kwargs={"prev_action": True})
    np.testing.assert_allclose(np.concatenate(got), np.concatenate(ref), atol=1e-5)


def test_centralized_policy_matches_vector_env() -> None:
    args = _args(centralized=True, history=2, time_feature=True)
    sc = train_scenario(args)
    venv, vn, base = make_vec_env(args, sc)
    model = make_model(args, venv)
    _warm_normalizer(venv, vn)
    raw = SharedPolicyVecEnv(num_envs=args.num_envs, scenario=sc, dt=args.dt, max_cycles=args.max_cycles,
                             time_feature=True)
    policy = _saved(args, model, base, vn).bind(raw)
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


# ---------------------------------------------------------------------------- on disk
@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A consensus-train-like run directory holding only its SB3 bundle ``final/``."""
    args = _args()
    venv, vn, base = make_vec_env(args, train_scenario(args))
    model = make_model(args, venv)
    out = tmp_path_factory.mktemp("run")
    save_bundle(out / "final", model=model, algo="ppo", layout=obs_layout(args, base),
                normalizer=Normalizer.from_vec_normalize(vn),
                info={"scenario": "paper-a", "set": RANDOM_PAPER, "dt": 0.05, "max_cycles": 12})
    return out


def test_a_bundle_is_refused_until_exported(run: Path, tmp_path: Path) -> None:
    env = consensus_env.parallel_env("paper-a", dt=0.05, max_cycles=5)
    with pytest.raises(InvalidParameterError) as exc:
        load_sb3_policy(f"sb3:{run}", env)
    assert "consensus-export sb3" in str(exc.value) and "\n" not in str(exc.value)
    target = export.export("sb3", run, tmp_path / "exported")
    policy = load_sb3_policy(f"sb3:{target}", env)
    twin = load_policy(target).bind(env)
    obs, _ = env.reset(seed=0)
    for _ in range(4):
        actions = policy.act(obs)
        expected, _ = twin.predict(np.stack([obs[a] for a in env.possible_agents]))
        for i, a in enumerate(env.possible_agents):
            assert actions[a].shape == (1,) and actions[a].dtype == np.float32
            np.testing.assert_allclose(actions[a], expected[i], atol=1e-6)
        obs, *_ = env.step(actions)


def test_exported_policy_through_consensus_eval(run: Path, tmp_path: Path) -> None:
    export.export("sb3", run)  # -> run/policy: sb3:RUN resolves to it
    out = tmp_path / "eval.json"
    rc = evaluate.main(["--scenario", "paper-a", "paper-b", "--policy", f"sb3:{run}", "zero",
                        "--seeds", "2", "--horizon", "1.0", "--dt", "0.05", "--json", str(out),
                        "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert {r["policy"] for r in res["results"]} == {f"sb3:{run}", "zero"}


def test_missing_paths_and_directories_that_hold_no_policy(tmp_path: Path) -> None:
    env = consensus_env.parallel_env("paper-a")
    with pytest.raises(InvalidParameterError, match="no such file"):
        load_sb3_policy(f"sb3:{tmp_path / 'nope'}", env)
    with pytest.raises(InvalidParameterError, match="no saved policy"):
        load_sb3_policy(f"sb3:{tmp_path}", env)
    with pytest.raises(InvalidParameterError, match="needs a path"):
        load_sb3_policy("sb3:", env)


def test_layout_sizes_and_observation_spec() -> None:
    lay = ObsLayout(max_degree=2, prev_action=True, time_feature=True, frame_stack=3)
    assert lay.frame_size == 3 + 6 + 2
    assert lay.obs_size == 33 == lay.observation().size
    central = ObsLayout(max_degree=2, centralized=True, n_agents=3)
    assert central.obs_size == 27 and central.observation().joint_agents == 3
    with pytest.raises(InvalidParameterError, match="layout"):
        ObsLayout.from_dict({"prev_action": True})
    assert make_scenario("paper-a").graph.max_degree == 2
