"""The BenchMARL task family: every shipped task loads, every v1 benchmark task is one with the
benchmark's env and passes TorchRL's ``check_env_specs``, every continuous-action algorithm
trains on a tiny budget with no user code, and the result is a ``benchmarl:PATH`` policy of
``consensus-eval`` (``--scenario`` and ``--task``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from consensus_env import benchmark
from consensus_env.benchmarl.tasks import list_tasks, task_config
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.scenarios import make_scenario

pytest.importorskip("benchmarl")

from torchrl.envs.utils import check_env_specs

from consensus_env.benchmarl.run import ALGORITHMS, RunArgs, main, make_experiment
from consensus_env.benchmarl.task import make_task

# a few hundred frames: each algorithm collects, trains and checkpoints at least once
TINY = ["--max-frames", "160", "--frames-per-batch", "80", "--n-envs", "4", "--hidden", "8",
        "--evaluation-episodes", "2", "--task-set", "max_cycles=20", "--set",
        "on_policy_minibatch_size=40", "on_policy_n_minibatch_iters=1", "off_policy_n_optimizer_steps=2",
        "off_policy_train_batch_size=16", "off_policy_memory_size=1000", "evaluation_interval=80"]


def test_every_shipped_task_is_a_valid_scenario() -> None:
    tasks = list_tasks()
    assert {"paper-a", "paper-b", "paper-c", "paper-d", "constant", "time-varying", "antagonistic",
            "links-markov", "noisy-delayed"} <= set(tasks)
    for name in tasks:
        config = task_config(name)
        if isinstance(config["scenario"], str):
            overrides = {k: v for k, v in config.items() if k not in ("scenario", "dt", "max_cycles")}
            assert make_scenario(config["scenario"], **overrides).n_agents >= 3
        assert BatchedConsensusEnv(**config).n >= 3


def test_every_v1_benchmark_task_is_a_shipped_task_with_the_benchmarks_env() -> None:
    assert set(benchmark.list_tasks()) <= set(list_tasks())
    rng = np.random.default_rng(0)
    for name in benchmark.list_tasks():
        expected = benchmark.get_task(name).make_env_kwargs("learner")
        config = task_config(name)
        assert config.keys() == expected.keys() and config["reward"] == "log_error" and config["scale_free"]
        assert {k: v for k, v in config.items() if k != "scenario"} == \
            {k: v for k, v in expected.items() if k != "scenario"}
        # the same episodes: observations and rewards of a few steps under the same actions and seeds
        ours, theirs = (BatchedConsensusEnv(batch_size=2, **kw) for kw in (config, expected))
        for env in (ours, theirs):
            env.seed_rows(range(2), [7, 8])
            env.reset_rows(np.arange(2))
        np.testing.assert_array_equal(ours.observe(), theirs.observe())
        for _ in range(3):
            a = rng.uniform(-1, 1, (2, ours.n))
            np.testing.assert_array_equal(ours.step(a)[0], theirs.step(a)[0])
            np.testing.assert_array_equal(ours.observe(), theirs.observe())
    # a file's keys beside "benchmark" override the task's; the lookup is case-insensitive
    assert make_task("Ring10-v1", max_cycles=7).config["max_cycles"] == 7
    assert task_config("ring10tv-v1")["method"] == "rk4"


@pytest.mark.parametrize("name", benchmark.list_tasks())
def test_v1_task_passes_check_env_specs_through_the_task_class(name: str) -> None:
    task = make_task(name, max_cycles=4)
    env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
    check_env_specs(env, seed=0)
    n = benchmark.get_task(name).n_agents
    assert task.group_map(env) == {"agents": [f"agent_{i}" for i in range(n)]}
    assert task.observation_spec(env)["agents", "observation"].shape == env.observation_spec[
        "agents", "observation"].shape[1:]
    assert task.state_spec(env)["state"].shape == (2 * n,)
    assert task.action_spec(env)["agents", "action"].shape == (n, 1)
    assert task.max_steps(env) == 4


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(InvalidParameterError, match="time-varying"):
        task_config("no-such-task")


def test_task_class_describes_the_env() -> None:
    task = make_task("links-markov", max_cycles=30)
    env = task.get_env_fun(num_envs=3, continuous_actions=True, seed=4, device="cpu")()
    assert task.max_steps(env) == 30
    assert task.group_map(env) == {"agents": [f"agent_{i}" for i in range(10)]}
    assert task.observation_spec(env)["agents", "observation"].shape == (10, 9)
    assert task.state_spec(env)["state"].shape == (20,)
    assert task.action_spec(env)["agents", "action"].shape == (10, 1)
    assert task.supports_continuous_actions() and not task.supports_discrete_actions()
    # the task's seed is the env rows' first seed
    td = env.reset()
    from consensus_env import parallel_env

    single, _ = parallel_env("time-varying", link_model="markov", link_mean_up=5.0,
                             link_mean_down=0.5).reset(seed=4 + 2)
    np.testing.assert_array_equal(td["agents", "observation"][2].numpy(), np.stack(list(single.values())))


@pytest.mark.parametrize("algorithm", [a for a in ALGORITHMS if a != "mappo"])
def test_each_algorithm_trains_on_a_tiny_budget(algorithm: str, tmp_path: Path) -> None:
    assert main(["--algorithm", algorithm, "--task", "constant", "--seed", "1",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    (folder,) = tmp_path.iterdir()
    assert folder.name.startswith(f"{algorithm}_constant_mlp")
    assert (folder / "checkpoints" / "checkpoint_160.pt").is_file()


def test_mappo_run_is_evaluated_by_consensus_eval(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from training.evaluation.evaluate import EvalArgs, evaluate

    assert main(["--algorithm", "mappo", "--task", "time-varying", "--seed", "0",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    printed = capsys.readouterr().out
    (folder,) = tmp_path.iterdir()
    assert f"--policy benchmarl:{folder}" in printed
    assert list(folder.glob("*.json"))  # BenchMARL's marl-eval results
    spec = f"benchmarl:{folder}"
    result = evaluate(EvalArgs(scenario=["time-varying"], policy=["zero", spec], seeds=2, horizon=0.5,
                               progress=False))
    learned = [r for r in result.results if r["policy"] == spec]
    assert len(learned) == 2 and all(np.isfinite(r["metrics"]["final_error"]) for r in learned)
    # the saved policy (folder/policy) is the experiment's: BenchMARL's own module, reloaded from its
    # checkpoint, gives the same deterministic actions
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from consensus_env.benchmarl.export import load_benchmarl_experiment
    from consensus_env.benchmarl.policy import load_benchmarl_policy
    from consensus_env.envs.batched import BatchedConsensusEnv

    assert (folder / "policy" / "policy.json").is_file()
    eng = BatchedConsensusEnv("time-varying", batch_size=2)
    eng.reset_rows(np.arange(2))
    policy = load_benchmarl_policy(spec, eng)
    obs = eng.observe()
    a, _ = policy.predict(obs.reshape(20, -1))
    experiment = load_benchmarl_experiment(folder)
    td = TensorDict({"agents": TensorDict({"observation": torch.from_numpy(obs)}, batch_size=(2, 10))},
                    batch_size=(2,))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        expected = experiment.policy(td).get(("agents", "action")).numpy().reshape(20, 1)
    experiment.close()
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-5)
    # parameter-shared and decentralised: it acts on 3 agents of degree <= its slots, and a graph of
    # larger maximum degree is refused with a clear message
    small = load_benchmarl_policy(spec, BatchedConsensusEnv("paper-a"))
    assert small.predict(np.zeros((3, 9)))[0].shape == (3, 1)
    with pytest.raises(InvalidParameterError, match="maximum degree 11"):
        load_benchmarl_policy(spec, BatchedConsensusEnv("constant", graph="star", n_agents=12))


def test_a_v1_task_trains_and_is_scored_by_the_benchmark(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    from training.task_runs import evaluate_on_task

    assert main(["--algorithm", "ippo", "--task", "Ring10-v1", "--seed", "0", "--save-folder", str(tmp_path),
                 *TINY]) == 0
    (folder,) = tmp_path.iterdir()
    assert f"consensus-eval --task Ring10-v1 --policy benchmarl:{folder}" in capsys.readouterr().out
    spec = f"benchmarl:{folder}"
    ev = evaluate_on_task(benchmark.get_task("Ring10-v1"), [spec], count=2)
    (row,) = [r for r in ev.rows() if r["policy"] == spec]
    assert row["n"] == 2 and np.isfinite(row["J"]) and np.isfinite(row["S"])


def test_bad_arguments_are_reported() -> None:
    with pytest.raises(InvalidParameterError, match="no field"):
        make_experiment(RunArgs(set=["no_such_field=1"]))
    with pytest.raises(InvalidParameterError, match="unknown"):
        make_experiment(RunArgs(task="no-such-task"))
    assert main(["--task", "no-such-task"]) == 2


@pytest.mark.parametrize("algorithm", ["mappo", "ippo"])
def test_sb3_ppo_flag_builds_sb3s_loss_init_and_gaussian(algorithm: str, tmp_path: Path) -> None:
    import torch
    from torchrl.modules import IndependentNormal

    from consensus_env.benchmarl import sb3_ppo

    def build(**kw: object) -> object:
        return make_experiment(RunArgs(algorithm=algorithm, task="constant", hidden=[16, 16], n_envs=2,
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
    # a Gaussian with one state-independent log-std, SB3's 0 (v1 tasks: the benchmark's -1.5)
    actor = loss.actor_network
    with loss.actor_network_params.to_module(actor):
        td = actor(ours.test_env.reset())  # type: ignore[attr-defined]
        dist = actor.get_dist(td)
    assert isinstance(dist, IndependentNormal)
    torch.testing.assert_close(td["agents", "scale"], torch.ones_like(td["agents", "scale"]))
    assert sb3_ppo.Sb3MappoConfig.associated_class() is sb3_ppo.Sb3Mappo
    from consensus_env.benchmarl.run import default_log_std

    assert default_log_std("Ring10-v1") == -1.5 and default_log_std("time-varying") == 0.0
    with pytest.raises(InvalidParameterError, match="--sb3-ppo"):
        make_experiment(RunArgs(algorithm="masac", sb3_ppo=True))
    with pytest.raises(InvalidParameterError, match="--sb3-ppo"):
        make_experiment(RunArgs(log_std_init=-1.0))


def test_sb3_ppo_run_on_a_v1_task_trains_and_is_scored(tmp_path: Path) -> None:
    from training.task_runs import evaluate_on_task

    assert main(["--algorithm", "mappo", "--sb3-ppo", "--task", "Ring10-v1", "--seed", "0",
                 "--save-folder", str(tmp_path), *TINY]) == 0
    (folder,) = tmp_path.iterdir()
    assert folder.name.startswith("sb3mappo_ring10-v1_mlp")
    spec = f"benchmarl:{folder}"
    ev = evaluate_on_task(benchmark.get_task("Ring10-v1"), [spec], count=2)
    (row,) = [r for r in ev.rows() if r["policy"] == spec]
    assert row["n"] == 2 and np.isfinite(row["J"]) and np.isfinite(row["S"])
