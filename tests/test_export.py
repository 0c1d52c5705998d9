"""Exporters into the safe format: the exported numpy policy acts as the framework's own deterministic
policy (SB3's ``predict``, BenchMARL's policy module in deterministic mode, RLlib's default PPO module
rebuilt from its state dict), and ``consensus-export`` writes it in one command.

References: each framework's own forward pass on the same observations (float32 inside the
frameworks, float64 in the saved policy: tolerance 1e-5).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
import torch

from consensus_env.errors import InvalidParameterError
from consensus_env.policies import (
    ObservationSpec,
    SavedPolicy,
    env_observation_spec,
    load_policy,
)
from consensus_env.wrappers import SharedPolicyVecEnv
from training import export

ATOL = 1e-5


def _venv(**kw: Any) -> SharedPolicyVecEnv:
    return SharedPolicyVecEnv(2, "paper-a", dt=0.05, max_cycles=20, **kw)


def _perturb(module: torch.nn.Module, seed: int = 0, scale: float = 0.4) -> None:
    """Random weights of a useful size (SB3's output gain 0.01 leaves every action near 0)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen, dtype=p.dtype))


def _obs(rows: int, size: int, seed: int = 1) -> np.ndarray:
    return (2.0 * np.random.default_rng(seed).standard_normal((rows, size))).astype(np.float32)


def _sb3_model(algo: str, venv: Any) -> Any:
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import A2C, PPO, SAC, TD3

    kw: dict[str, Any] = {"seed": 0, "device": "cpu"}
    if algo == "ppo":
        model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, policy_kwargs={"net_arch": [16, 12]}, **kw)
    elif algo == "a2c":
        model = A2C("MlpPolicy", venv, n_steps=8, policy_kwargs={"net_arch": [16]}, **kw)
    elif algo == "ppo-relu":
        model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8,
                    policy_kwargs={"net_arch": [16], "activation_fn": torch.nn.ReLU}, **kw)
    elif algo == "sac":
        model = SAC("MlpPolicy", venv, buffer_size=100, policy_kwargs={"net_arch": [16, 16]}, **kw)
    elif algo == "td3":
        model = TD3("MlpPolicy", venv, buffer_size=100, policy_kwargs={"net_arch": [16, 8]}, **kw)
    else:
        model = RecurrentPPO("MlpLstmPolicy", venv, n_steps=8, batch_size=8,
                             policy_kwargs={"net_arch": [12], "lstm_hidden_size": 8}, **kw)
    _perturb(model.policy)
    return model


@pytest.mark.parametrize("algo", ["ppo", "a2c", "ppo-relu", "sac", "td3"])
def test_sb3_mlp_policies_act_as_sb3(algo: str) -> None:
    venv = _venv()
    model = _sb3_model(algo, venv)
    spec, weights = export.from_sb3(model, observation=env_observation_spec(venv))
    policy = SavedPolicy(spec, weights)
    assert spec.network.squash == ("tanh" if algo in ("sac", "td3") else "clip")
    assert spec.origin["framework"] == "sb3" and spec.versions["stable-baselines3"]
    obs = _obs(64, venv.observation_space.shape[0])
    expected, _ = model.predict(obs, deterministic=True)
    got, _ = policy.forward(obs)
    np.testing.assert_allclose(got, np.asarray(expected).reshape(-1, 1), rtol=0, atol=ATOL)
    assert np.std(expected) > 0.05  # not a constant policy


def test_sb3_vec_normalize_statistics_become_the_normaliser() -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    venv = _venv(prev_action=True)
    vn = VecNormalize(venv, clip_obs=3.0)
    size = venv.observation_space.shape[0]
    rng = np.random.default_rng(4)
    vn.obs_rms.mean = rng.standard_normal(size)
    vn.obs_rms.var = rng.uniform(0.1, 4.0, size)
    vn.training = False
    model = _sb3_model("ppo", vn)
    spec, weights = export.from_sb3(model, observation=env_observation_spec(venv), vec_normalize=vn)
    assert spec.normalizer == {"clip": 3.0, "eps": float(vn.epsilon)}
    obs = _obs(64, size, seed=5)
    expected, _ = model.predict(vn.normalize_obs(obs), deterministic=True)
    got, _ = SavedPolicy(spec, weights).forward(obs)
    np.testing.assert_allclose(got, np.asarray(expected).reshape(-1, 1), rtol=0, atol=ATOL)


def test_sb3_recurrent_ppo_keeps_the_lstm_state_across_steps_and_episode_starts() -> None:
    venv = _venv()
    model = _sb3_model("recurrent-ppo", venv)
    spec, weights = export.from_sb3(model, observation=env_observation_spec(venv))
    assert (spec.network.pre, spec.network.cell, spec.network.cell_size, spec.network.post) == ((), "lstm", 8,
                                                                                              (12,))
    policy = SavedPolicy(spec, weights)
    rows, size = 6, venv.observation_space.shape[0]
    starts = np.zeros((7, rows), dtype=bool)
    starts[0] = True
    starts[3, [1, 4]] = True  # two rows start a new episode mid-way
    starts[5, 2] = True
    sb3_state, ours = None, policy.initial_state(rows)
    for k in range(7):
        obs = _obs(rows, size, seed=10 + k)
        expected, sb3_state = model.predict(obs, state=sb3_state, episode_start=starts[k], deterministic=True)
        h, c = ours
        h, c = h.copy(), c.copy()
        h[starts[k]] = 0.0
        c[starts[k]] = 0.0
        got, ours = policy.forward(obs, (h, c))
        np.testing.assert_allclose(got, np.asarray(expected).reshape(-1, 1), rtol=0, atol=ATOL)
        np.testing.assert_allclose(ours[0], sb3_state[0][0], rtol=0, atol=ATOL)  # SB3: (layers, rows, H)


def test_sb3_refuses_what_the_format_cannot_hold() -> None:
    from stable_baselines3 import PPO

    venv = _venv()
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, use_sde=True, seed=0, device="cpu")
    with pytest.raises(InvalidParameterError, match="gSDE"):
        export.from_sb3(model, observation=env_observation_spec(venv))
    model = _sb3_model("ppo", venv)
    wrong = env_observation_spec(_venv(prev_action=True))
    with pytest.raises(InvalidParameterError, match="observations of shape"):
        export.from_sb3(model, observation=wrong)
    with pytest.raises(InvalidParameterError, match="not exportable"):
        export.from_sb3(object(), observation=wrong)


# ---------------------------------------------------------------------------- consensus-export sb3
def test_consensus_export_sb3_writes_the_policy_of_a_bundle(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from training.sb3_policy import Normalizer, ObsLayout, save_bundle

    venv = _venv(prev_action=True)
    model = _sb3_model("ppo", venv)
    size = venv.observation_space.shape[0]
    norm = Normalizer(mean=np.linspace(-1, 1, size), var=np.linspace(0.5, 2, size), clip_obs=5.0,
                      epsilon=1e-8)
    run = tmp_path / "run"
    save_bundle(run / "final", model=model, algo="ppo", layout=ObsLayout(max_degree=2, prev_action=True,
                                                                          n_agents=3),
                normalizer=norm, info={"scenario": "paper-a", "set": [], "dt": 0.05, "max_cycles": 20})
    assert export.main(["sb3", str(run)]) == 0
    assert "policy" in capsys.readouterr().out
    policy = load_policy(run / "policy")
    assert policy.spec.scenario == {"scenario": "paper-a", "set": [], "dt": 0.05, "max_cycles": 20}
    assert policy.spec.task is None and not policy.spec.observation.scale_free
    obs = _obs(30, size, seed=2)
    z = np.clip((obs - norm.mean) / np.sqrt(norm.var + 1e-8), -5, 5).astype(np.float32)
    expected, _ = model.predict(z, deterministic=True)
    np.testing.assert_allclose(policy.forward(obs)[0], np.asarray(expected).reshape(-1, 1), atol=ATOL)
    # a missing run: one line, status 2
    assert export.main(["sb3", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no such file" in err


# ---------------------------------------------------------------------------- RLlib
def _rllib_module(size: int, hidden: list[int], head: list[int], seed: int = 0) -> torch.nn.Module:
    """A module holding RLlib's default PPO torch parameter names (encoder.actor_encoder.net.mlp.*,
    encoder.critic_encoder.net.mlp.*, pi.net.mlp.*, vf.net.mlp.*), TorchMLP's layout: Linear, Tanh, ..."""
    def mlp(widths: list[int], out: int | None) -> torch.nn.Module:
        layers: list[torch.nn.Module] = []
        for a, b in itertools.pairwise(widths):
            layers += [torch.nn.Linear(a, b), torch.nn.Tanh()]
        if out is not None:
            layers.append(torch.nn.Linear(widths[-1], out))
        net = torch.nn.Module()
        net.mlp = torch.nn.Sequential(*layers)
        return net

    torch.manual_seed(seed)
    root = torch.nn.Module()
    root.encoder = torch.nn.Module()
    for part in ("actor_encoder", "critic_encoder"):
        enc = torch.nn.Module()
        enc.net = mlp([size, *hidden], None)
        setattr(root.encoder, part, enc)
    root.pi, root.vf = torch.nn.Module(), torch.nn.Module()
    root.pi.net = mlp([hidden[-1], *head], 2)  # mean and log-std of one action
    root.vf.net = mlp([hidden[-1]], 1)
    return root


@pytest.mark.parametrize("head", [[], [8]])
def test_rllib_default_ppo_module_acts_as_its_mean(head: list[int]) -> None:
    venv = _venv()
    obs_spec = env_observation_spec(venv)
    module = _rllib_module(obs_spec.size, [16, 12], head)
    for source in (module, module.state_dict(), {k: v.numpy() for k, v in module.state_dict().items()}):
        spec, weights = export.from_rllib(source, observation=obs_spec, scenario={"scenario": "paper-a"})
        obs = _obs(40, obs_spec.size)
        with torch.no_grad():
            x = torch.from_numpy(obs)
            latent = module.encoder.actor_encoder.net.mlp(x)
            expected = torch.clamp(module.pi.net.mlp(latent)[:, :1], -1, 1).numpy()
        got, _ = SavedPolicy(spec, weights).forward(obs)
        np.testing.assert_allclose(got, expected, rtol=0, atol=ATOL)
    assert spec.network.pre == (16, 12, *head) and spec.origin["framework"] == "rllib"


def test_rllib_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obs_spec = env_observation_spec(_venv())
    with pytest.raises(InvalidParameterError, match=r"pi\.net\.mlp"):
        export.from_rllib({"foo.weight": np.zeros((2, 2))}, observation=obs_spec)
    other = ObservationSpec(size=obs_spec.size + 1, max_degree=2, prev_action=True, time_feature=False,
                            scale_free=False, action_gain=0.0)
    with pytest.raises(InvalidParameterError, match="reads"):
        export.from_rllib(_rllib_module(obs_spec.size, [8], []), observation=other)
    run = tmp_path / "rl"
    (run / "final_rllib").mkdir(parents=True)
    (run / "final_rllib" / "policy.json").write_text('{"format": 1, "layout": {"max_degree": 2}}')
    rc = export.main(["rllib", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1
    try:
        import ray  # noqa: F401
    except ImportError:
        assert "ray" in err


# ---------------------------------------------------------------------------- BenchMARL
def _benchmarl_experiment(tmp_path: Path, **kw: Any) -> Any:
    pytest.importorskip("benchmarl")
    from consensus_env.benchmarl.run import RunArgs, make_experiment

    return make_experiment(RunArgs(task=kw.pop("task", "Ring10-v1"), hidden=[16, 16], n_envs=2,
                                   frames_per_batch=40, max_frames=40, save_folder=str(tmp_path),
                                   set=["loggers=[]"], **kw))


def _benchmarl_actions(experiment: Any, obs: np.ndarray) -> np.ndarray:
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    n = len(experiment.group_map["agents"])
    b = obs.shape[0] // n
    td = TensorDict({"agents": TensorDict({"observation": torch.from_numpy(obs).reshape(b, n, -1)},
                                          batch_size=(b, n))}, batch_size=(b,))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return experiment.policy(td).get(("agents", "action")).numpy().reshape(-1, 1)


@pytest.mark.parametrize(("algorithm", "sb3_ppo", "squash"),
                         [("mappo", False, "tanh"), ("ippo", False, "tanh"), ("mappo", True, "clip")])
def test_benchmarl_actor_acts_as_benchmarl(algorithm: str, sb3_ppo: bool, squash: str,
                                           tmp_path: Path) -> None:
    experiment = _benchmarl_experiment(tmp_path, algorithm=algorithm, sb3_ppo=sb3_ppo)
    _perturb(experiment.policy, scale=0.3)
    from consensus_env.benchmarl.export import from_benchmarl

    spec, weights = from_benchmarl(experiment)
    assert spec.task == "Ring10-v1" and spec.network.squash == squash and spec.observation.scale_free
    obs = _obs(40, spec.observation.size)  # 4 copies of the 10 agents
    expected = _benchmarl_actions(experiment, obs)  # (the Gaussian's mean is clipped by the env, as here)
    np.testing.assert_allclose(SavedPolicy(spec, weights).forward(obs)[0], np.clip(expected, -1, 1), rtol=0,
                               atol=ATOL)
    assert np.std(expected) > 0.05
    experiment.close()


def test_benchmarl_scenario_task_records_its_options(tmp_path: Path) -> None:
    experiment = _benchmarl_experiment(tmp_path, task="time-varying", algorithm="ippo",
                                       task_set=["max_cycles=20"])
    from consensus_env.benchmarl.export import from_benchmarl

    spec, _ = from_benchmarl(experiment)
    assert spec.task is None and spec.scenario is not None
    assert spec.scenario["benchmarl_task"] == "time-varying" and spec.scenario["max_cycles"] == 20
    experiment.close()


def test_consensus_export_ctrl_c_and_bad_framework(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    def interrupted(*args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "export", interrupted)
    assert export.main(["sb3", "anything"]) == 130
    assert capsys.readouterr().err.strip() == "consensus-export: interrupted"
    with pytest.raises(SystemExit) as exc:  # argparse: an unknown framework
        export.main(["keras", "x"])
    assert exc.value.code == 2
