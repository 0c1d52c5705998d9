"""The BenchMARL task family and trainer: every shipped task names a benchmark task and builds its
env, passes TorchRL's ``check_env_specs``, every continuous-action algorithm trains on a tiny budget
with no user code (TorchRL's current collector, no deprecation warning), and the result is a
``benchmarl:PATH`` policy of ``consensus-eval --task``."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from consensus_env import benchmark
from consensus_env.benchmarl.tasks import list_tasks, task_config
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError

pytest.importorskip("benchmarl")

from torchrl.envs.utils import check_env_specs

from consensus_env.benchmarl.task import make_task
from training.benchmarl.run import ALGORITHMS, RunArgs, main, make_experiment
from training.evaluation.tasks import evaluate_task, task_seeds

# a few hundred frames: each algorithm collects, trains and checkpoints at least once
TINY = ["--max-frames", "160", "--frames-per-batch", "80", "--n-envs", "4", "--hidden", "8",
        "--evaluation-episodes", "2", "--task-set", "max_cycles=20", "--set",
        "on_policy_minibatch_size=40", "on_policy_n_minibatch_iters=1", "off_policy_n_optimizer_steps=2",
        "off_policy_train_batch_size=16", "off_policy_memory_size=1000", "evaluation_interval=80"]
SUITE_TASKS = list(dict.fromkeys(t for suite in benchmark.SUITES.values() for t in suite))


def test_every_shipped_task_is_a_benchmark_task_id_and_nothing_else() -> None:
    import importlib.resources

    import yaml

    assert list_tasks() == sorted(SUITE_TASKS)  # one file per task of every suite
    root = importlib.resources.files("consensus_env.benchmarl") / "conf"
    for name in list_tasks():
        assert yaml.safe_load((root / f"{name}.yaml").read_text()) == {"benchmark": name}


@pytest.mark.parametrize("name", SUITE_TASKS)
def test_each_task_has_the_benchmarks_env(name: str) -> None:
    expected = benchmark.get_task(name).make_env_kwargs("learner")
    config = task_config(name)
    assert config.keys() == expected.keys() and config["reward"] == "log_error"
    assert config == expected
    # the same episodes: observations and rewards of a few steps under the same actions and seeds
    rng = np.random.default_rng(0)
    ours, theirs = (BatchedConsensusEnv(batch_size=2, **kw) for kw in (config, expected))
    for env in (ours, theirs):
        env.seed_rows(range(2), [7, 8])
        env.reset_rows(np.arange(2))
    np.testing.assert_array_equal(ours.observe(), theirs.observe())
    for _ in range(3):
        a = rng.uniform(-1, 1, (2, ours.n))
        np.testing.assert_array_equal(ours.step(a)[0], theirs.step(a)[0])
        np.testing.assert_array_equal(ours.observe(), theirs.observe())
    task = make_task(name, max_cycles=4)
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    check_env_specs(env, seed=0)
    n = benchmark.get_task(name).n_agents
    assert task.name == name and task.group_map(env) == {"agents": [f"agent_{i}" for i in range(n)]}
    assert task.observation_spec(env)["agents", "observation"].shape == env.observation_spec[
        "agents", "observation"].shape[1:]
    assert task.state_spec(env)["state"].shape == (2 * n,)
    assert task.action_spec(env)["agents", "action"].shape == (n, 1)
    assert task.max_steps(env) == 4


def test_lookup_is_forgiving_and_unknown_names_name_the_known_ones() -> None:
    assert task_config("ring10tv-v1")["method"] == "rk4"
    assert make_task("Ring10-v1", max_cycles=7).config["max_cycles"] == 7
    with pytest.raises(InvalidParameterError, match="Ring10-v1"):
        task_config("time-varying")  # a scenario, not a task


def test_task_class_describes_the_env() -> None:
    from consensus_env import parallel_env

    task = make_task("SmallWorld20Links-v1", max_cycles=30)
    env = task.get_env_fun(num_envs=3, continuous_actions=True, seed=4, device="cpu")()
    size = BatchedConsensusEnv(**task_config("SmallWorld20Links-v1")).obs_size
    assert task.max_steps(env) == 30
    assert task.group_map(env) == {"agents": [f"agent_{i}" for i in range(20)]}
    assert task.observation_spec(env)["agents", "observation"].shape == (20, size)
    assert task.state_spec(env)["state"].shape == (40,)
    assert task.supports_continuous_actions() and not task.supports_discrete_actions()
    # the task's seed is the env rows' first seed
    td = env.reset()
    single, _ = parallel_env(**{**task_config("SmallWorld20Links-v1"), "max_cycles": 30}).reset(seed=4 + 2)
    np.testing.assert_allclose(td["agents", "observation"][2].numpy(), np.stack(list(single.values())),
                               rtol=1e-6)


@pytest.mark.parametrize("algorithm", [a for a in ALGORITHMS if a != "mappo"])
def test_each_algorithm_trains_on_a_tiny_budget(algorithm: str, tmp_path: Path) -> None:
    assert main(["--algorithm", algorithm, "--task", "Ring10-v1", "--seed", "1",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    (folder,) = tmp_path.iterdir()
    assert folder.name.startswith(f"{algorithm}_ring10-v1_mlp")
    assert (folder / "checkpoints" / "checkpoint_160.pt").is_file()


def test_experiments_use_torchrls_current_collector(tmp_path: Path) -> None:
    """BenchMARL names TorchRL's deprecated SyncDataCollector; the runner's experiments are built with
    its current name, Collector, and warn nothing about it."""
    from torchrl.collectors import Collector

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        experiment = make_experiment(RunArgs(task="Ring10-v1", n_envs=2, frames_per_batch=40, max_frames=40,
                                             hidden=[8], save_folder=str(tmp_path),
                                             task_set=["max_cycles=20"], set=["loggers=[]"]))
    assert type(experiment.collector) is Collector
    assert not [w for w in caught if "SyncDataCollector" in str(w.message)]
    import benchmarl.experiment.experiment as module
    from torchrl.collectors import SyncDataCollector

    assert module.SyncDataCollector is SyncDataCollector  # restored after the build


def test_mappo_run_is_scored_by_consensus_eval_and_acts_like_benchmarls_module(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--algorithm", "mappo", "--task", "Ring10-v1", "--seed", "0",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    printed = capsys.readouterr().out
    (folder,) = tmp_path.iterdir()
    assert f"consensus-eval --task Ring10-v1 --policy benchmarl:{folder}" in printed
    assert list(folder.glob("*.json"))  # BenchMARL's marl-eval results
    spec = f"benchmarl:{folder}"
    task = benchmark.get_task("Ring10-v1")
    ev = evaluate_task(task, [spec], seeds=task_seeds(task, count=2))
    (row,) = [r for r in ev.rows() if r["policy"] == spec]
    assert row["n"] == 2 and np.isfinite(row["J"]) and np.isfinite(row["S"])
    # the saved policy (folder/policy) is the experiment's: BenchMARL's own module, reloaded from its
    # checkpoint, gives the same deterministic actions
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from training.benchmarl.export import load_benchmarl_experiment
    from training.policies import resolve

    assert (folder / "policy" / "policy.json").is_file()
    entry = resolve(spec)
    eng = BatchedConsensusEnv(batch_size=2, **task_config("Ring10-v1"))
    eng.reset_rows(np.arange(2))
    policy = entry.factory(eng)  # type: ignore[misc]
    obs = eng.observe()
    a, _ = policy.predict(obs.reshape(20, -1))
    experiment = load_benchmarl_experiment(folder)
    td = TensorDict({"agents": TensorDict({"observation": torch.from_numpy(obs.astype(np.float32))},
                                          batch_size=(2, 10))}, batch_size=(2,))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = experiment.policy(td).get(("agents", "action")).numpy().reshape(20, 1)
    experiment.close()
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-5)
    # parameter-shared and decentralised: it acts on 3 agents of degree <= its slots, and a graph of
    # larger maximum degree is refused with a clear message
    paper = BatchedConsensusEnv(**benchmark.get_task("Paper3-v1").make_env_kwargs())
    small = entry.factory(paper)  # type: ignore[misc]
    assert small.predict(np.zeros((3, obs.shape[-1])))[0].shape == (3, 1)
    star = {**task_config("Ring10-v1"), "scenario": "constant", "graph": "star", "n_agents": 12}
    with pytest.raises(InvalidParameterError, match="maximum degree 11"):
        entry.factory(BatchedConsensusEnv(**star))  # type: ignore[misc]


def test_bad_arguments_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(InvalidParameterError, match="no field"):
        make_experiment(RunArgs(set=["no_such_field=1"]))
    with pytest.raises(InvalidParameterError, match="unknown"):
        make_experiment(RunArgs(task="no-such-task"))
    for argv, word in ((["--task", "no-such-task"], "no-such-task"), (["--sb3-ppo", "--algorithm", "masac"],
                                                                      "--sb3-ppo"),
                       (["--n-envs", "0"], "--n-envs")):
        assert main(argv) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("python -m training.benchmarl: error:") and word in line


@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_sb3_ppo_flag_builds_sb3s_loss_init_and_gaussian(algorithm: str, tmp_path: Path) -> None:
    import torch
    from torchrl.modules import IndependentNormal

    from training.benchmarl import sb3_ppo

    def build(**kw: object) -> object:
        return make_experiment(RunArgs(algorithm=algorithm, task="Ring10-v1", hidden=[16, 16], n_envs=2,
                                       frames_per_batch=40, max_frames=40, save_folder=str(tmp_path),
                                       task_set=["max_cycles=20"], set=["loggers=[]"], **kw))

    plain, ours = build(), build(sb3_ppo=True)
    assert plain.losses["agents"].normalize_advantage is False  # type: ignore[attr-defined]
    loss = ours.losses["agents"]  # type: ignore[attr-defined]
    assert loss.normalize_advantage is True and loss.normalize_advantage_exclude_dims == (-1,)
    assert isinstance(ours.algorithm, (sb3_ppo.Sb3Mappo, sb3_ppo.Sb3Ippo))  # type: ignore[attr-defined]

    # on a collected batch, before any update (probability ratio 1), the clipped objective is
    # -mean(advantage): BenchMARL's raw advantages, ours standardised (0 for any shift and scale)
    def objectives(experiment: object) -> tuple[float, float]:
        e: Any = experiment
        batch = e.algorithm.process_batch("agents", next(iter(e.collector)).clone())
        moved = batch.clone()
        moved["agents", "advantage"] = 10 * batch["agents", "advantage"] + 3
        return tuple(float(e.losses["agents"](td)["loss_objective"]) for td in (batch, moved))  # type: ignore[return-value]

    raw, raw_moved = objectives(plain)
    assert raw != pytest.approx(raw_moved) and abs(raw) > 1e-3
    assert objectives(ours) == pytest.approx((0.0, 0.0), abs=1e-5)

    def weights(params: object) -> list[torch.Tensor]:
        return [p.detach() for p in params.values(True, True) if p.dim() >= 2]  # type: ignore[attr-defined]

    # orthogonal: W W^T = gain^2 I (rows <= columns) or W^T W = gain^2 I, per agent matrix
    def gain(w: torch.Tensor) -> float:
        m = w.reshape(-1, *w.shape[-2:])[0]
        gram = m @ m.T if m.shape[0] <= m.shape[1] else m.T @ m
        g2 = float(gram[0, 0])
        torch.testing.assert_close(gram, g2 * torch.eye(gram.shape[0]), atol=1e-5, rtol=0)
        return g2 ** 0.5

    actor, critic = weights(loss.actor_network_params), weights(loss.critic_network_params)
    assert [round(gain(w), 4) for w in actor] == [round(2 ** 0.5, 4)] * 2 + [0.01]
    assert [round(gain(w), 4) for w in critic] == [round(2 ** 0.5, 4)] * 2 + [1.0]
    assert actor[-1].shape[-2] == 1  # the MLP outputs the mean only
    biases = [p for p in loss.actor_network_params.values(True, True) if p.dim() == 1 and p.numel() > 1]
    assert all(float(b.detach().abs().max()) == 0 for b in biases)
    # a Gaussian with one state-independent log-std, the benchmark's SB3 learner's -1.5
    actor = loss.actor_network
    with loss.actor_network_params.to_module(actor):
        td = actor(ours.test_env.reset())  # type: ignore[attr-defined]
        dist = actor.get_dist(td)
    assert isinstance(dist, IndependentNormal)
    scale = td["agents", "scale"]
    torch.testing.assert_close(scale, torch.full_like(scale, float(np.exp(-1.5))))
    assert sb3_ppo.Sb3MappoConfig.associated_class() is sb3_ppo.Sb3Mappo
    with pytest.raises(InvalidParameterError, match="--sb3-ppo"):
        make_experiment(RunArgs(algorithm="masac", sb3_ppo=True))
    with pytest.raises(InvalidParameterError, match="--sb3-ppo"):
        make_experiment(RunArgs(log_std_init=-1.0))


def test_sb3_ppo_run_on_a_v1_task_trains_and_is_scored(tmp_path: Path) -> None:
    assert main(["--algorithm", "mappo", "--sb3-ppo", "--task", "Ring10-v1", "--seed", "0",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    (folder,) = tmp_path.iterdir()
    assert folder.name.startswith("sb3mappo_ring10-v1_mlp")
    spec = f"benchmarl:{folder}"
    task = benchmark.get_task("Ring10-v1")
    ev = evaluate_task(task, [spec], seeds=task_seeds(task, count=2))
    (row,) = [r for r in ev.rows() if r["policy"] == spec]
    assert row["n"] == 2 and np.isfinite(row["J"]) and np.isfinite(row["S"])
