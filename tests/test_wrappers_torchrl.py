"""The native TorchRL env: TorchRL's spec check, row b of seed s == a single env seeded s + b
(bit for bit, across TorchRL's autoresets), partial resets, zero-copy outputs, ParallelEnv and
Collector over it."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from tensordict import TensorDict  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from consensus_env import parallel_env  # noqa: E402
from consensus_env.benchmarl.tasks import list_tasks, task_config  # noqa: E402
from consensus_env.envs.vector_env import ConsensusVectorEnv  # noqa: E402
from consensus_env.errors import InvalidActionError, InvalidParameterError, UnknownParameterError  # noqa: E402
from consensus_env.wrappers.torchrl import GROUP, ConsensusTorchEnv  # noqa: E402

CASES: list[dict[str, Any]] = [
    {"scenario": "paper-a"},
    {"scenario": "time-varying", "n_agents": 6, "prev_action": True, "time_feature": True},
    {"scenario": "antagonistic", "n_agents": 7, "graph_obs": True, "reward": "shared"},
    {"scenario": "constant", "n_agents": 5, "link_model": "markov", "link_mean_up": 0.03,
     "link_mean_down": 0.02, "obs_noise_std": 0.05, "own_noise_std": 0.02, "delay_steps": 2},
    # the divergence guard ends rows at different steps: partial resets inside a rollout
    {"scenario": "constant", "n_agents": 4, "divergence_bound": 3.0, "u_max": 40.0},
]


@pytest.mark.parametrize("name", list_tasks())
def test_check_env_specs_on_every_task(name: str) -> None:
    env = ConsensusTorchEnv(num_envs=3, **{**task_config(name), "max_cycles": 5})
    check_env_specs(env, seed=0)
    td = env.rollout(12, break_when_any_done=False)
    assert td.batch_size == (3, 12)
    assert td["next", GROUP, "reward"].shape == (3, 12, env.n_agents, 1)
    assert td["next", "done"].sum() == 3 * 2  # truncated at steps 5 and 10, every row


def _single_rollout(kw: dict[str, Any], seed: int, actions: np.ndarray, max_cycles: int
                    ) -> dict[str, list[np.ndarray]]:
    """One PettingZoo env under ``actions (T, n)``, reset right after every end (TorchRL's
    autoreset): the observations after each step and reset, rewards, dones, states."""
    env = parallel_env(max_cycles=max_cycles, **kw)
    obs, _ = env.reset(seed=seed)
    out: dict[str, list[np.ndarray]] = {"obs": [], "next_obs": [], "reward": [], "done": [], "state": []}
    for a in actions:
        out["obs"].append(np.stack(list(obs.values())))
        nxt, rew, term, trunc, _ = env.step({ag: a[i:i + 1] for i, ag in enumerate(env.possible_agents)})
        out["next_obs"].append(np.stack(list(nxt.values())))
        out["state"].append(env.state())
        out["reward"].append(np.array(list(rew.values()), dtype=np.float32))
        done = any(term.values()) or any(trunc.values())
        out["done"].append(np.array(done))
        obs = env.reset()[0] if done else nxt
    return out


@pytest.mark.parametrize("kw", CASES)
def test_rows_equal_single_envs_seeded_s_plus_b(kw: dict[str, Any]) -> None:
    b, seed, max_cycles, steps = 3, 11, 6, 20
    env = ConsensusTorchEnv(num_envs=b, max_cycles=max_cycles, **kw)
    n = env.n_agents
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, b, n)).astype(np.float32)
    assert env.set_seed(seed) == seed + b
    td = env.reset()
    first_obs = td[GROUP, "observation"].numpy().copy()
    rows: dict[str, list[np.ndarray]] = {"obs": [], "next_obs": [], "reward": [], "done": [], "state": []}
    for t in range(steps):
        td[GROUP, "action"] = torch.from_numpy(actions[t])[..., None]
        rows["obs"].append(td[GROUP, "observation"].numpy().copy())
        out, td = env.step_and_maybe_reset(td)
        nxt = out["next"]
        rows["next_obs"].append(nxt[GROUP, "observation"].numpy().copy())
        rows["state"].append(nxt["state"].numpy().copy())
        rows["reward"].append(nxt[GROUP, "reward"].numpy()[..., 0].copy())
        rows["done"].append(nxt["done"].numpy()[:, 0].copy())
        assert (nxt[GROUP, "done"].numpy()[..., 0] == nxt["done"].numpy()).all()
    for i in range(b):
        single = _single_rollout(kw, seed + i, actions[:, i], max_cycles)
        for key in rows:
            np.testing.assert_array_equal(np.stack([r[i] for r in rows[key]]), np.stack(single[key]),
                                          err_msg=f"row {i}, {key}")
    # the Gymnasium vector env seeded s starts its rows on the same episodes
    vec = ConsensusVectorEnv(b, max_cycles=max_cycles, **kw)
    vec_obs, _ = vec.reset(seed=seed)
    np.testing.assert_array_equal(vec_obs, first_obs.reshape(b, -1))


def test_partial_reset_starts_only_the_masked_rows() -> None:
    env = ConsensusTorchEnv("constant", num_envs=3, n_agents=4, max_cycles=50)
    env.set_seed(3)
    td = env.reset()
    for _ in range(4):
        td[GROUP, "action"] = torch.full((3, 4, 1), 0.5)
        td = env.step(td)["next"]
    before = td[GROUP, "observation"].clone()
    # what _reset returns itself: the current observations of the rows it does not reset
    out = env._reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3]))
    after = out[GROUP, "observation"]
    assert torch.equal(after[[0, 2]], before[[0, 2]])
    assert not torch.equal(after[1], before[1])
    assert env.engine.steps.tolist() == [4, 0, 4]
    assert torch.equal(out["state"][1], torch.from_numpy(env.engine.state(1)))
    # through EnvBase.reset, as collectors call it: the per-agent mask works the same way
    agent_mask = torch.zeros(3, 4, 1, dtype=torch.bool)
    agent_mask[2] = True
    td[GROUP, "_reset"] = agent_mask
    reset = env.reset(td)
    assert env.engine.steps.tolist() == [4, 0, 0]
    assert torch.equal(reset[GROUP, "observation"][2], torch.from_numpy(env.engine.observe()[2]))
    assert torch.equal(reset[GROUP, "observation"][0], before[0])


def test_outputs_share_memory_with_the_engine_on_cpu() -> None:
    env = ConsensusTorchEnv("time-varying", num_envs=2, max_cycles=10)
    td = env.reset()
    td[GROUP, "action"] = torch.zeros(2, 10, 1)
    nxt = env.step(td)["next"]
    assert np.shares_memory(nxt[GROUP, "observation"].numpy(), env._obs)


def test_state_is_the_clipped_global_state() -> None:
    env = ConsensusTorchEnv("constant", num_envs=2, n_agents=5, max_cycles=10)
    td = env.reset()
    single = parallel_env("constant", n_agents=5, max_cycles=10)
    for b in range(2):
        np.testing.assert_array_equal(td["state"][b].numpy(), env.engine.state(b))
    assert td["state"].shape == (2, 10) and single.state().shape == (10,)
    first = td["state"].clone()
    td[GROUP, "action"] = torch.ones(2, 5, 1)
    nxt = env.step(td)["next"]
    np.testing.assert_array_equal(nxt["state"].numpy(), env.engine.states())
    assert torch.equal(td["state"], first)  # each step's state is a fresh tensor, not a view of the engine


def test_bad_arguments_raise_typed_errors() -> None:
    with pytest.raises(InvalidParameterError, match="num_envs"):
        ConsensusTorchEnv(num_envs=0)
    with pytest.raises(InvalidParameterError, match="device"):
        ConsensusTorchEnv(device="no-such-device")
    with pytest.raises(UnknownParameterError, match="frobnicate"):
        ConsensusTorchEnv(frobnicate=1)
    env = ConsensusTorchEnv(num_envs=2)
    with pytest.raises(InvalidParameterError, match="seed"):
        env.set_seed(-1)
    td = env.reset()
    td[GROUP, "action"] = torch.zeros(2, 3, 2)
    with pytest.raises(InvalidActionError, match="shape"):
        env._step(td)
    td[GROUP, "action"] = torch.full((2, 3, 1), float("nan"))
    with pytest.raises(InvalidActionError, match="finite"):
        env.step(td)


def test_parallel_env_rows_count_on_across_workers() -> None:
    from torchrl.envs import ParallelEnv

    def make() -> ConsensusTorchEnv:
        return ConsensusTorchEnv("constant", num_envs=2, n_agents=4, max_cycles=5)

    penv = ParallelEnv(2, make)
    try:
        penv.set_seed(5)
        td = penv.reset()
        assert td.batch_size == (2, 2)
        obs = td[GROUP, "observation"].reshape(4, 4, -1).numpy()
        for row in range(4):
            single, _ = parallel_env("constant", n_agents=4, max_cycles=5).reset(seed=5 + row)
            np.testing.assert_array_equal(obs[row], np.stack(list(single.values())))
        check_env_specs(penv)
        roll = penv.rollout(7, break_when_any_done=False)
        assert roll["next", "done"].sum() == 4
    finally:
        penv.close()


def test_collector_collects_over_autoresets() -> None:
    from torchrl.collectors import Collector

    env = ConsensusTorchEnv("time-varying", num_envs=4, max_cycles=8)
    collector = Collector(env, None, frames_per_batch=4 * 10, total_frames=4 * 30)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 3 and all(b.batch_size == (4, 10) for b in batches)
    dones = torch.cat([b["next", "done"] for b in batches], dim=1)[:, :, 0]
    assert dones.sum() == 4 * 3  # steps 8, 16, 24 of every row
    steps = torch.cat([b["collector", "traj_ids"] for b in batches], dim=1)
    assert steps.unique().numel() == 4 * 4  # 4 rows x 4 trajectories (the last unfinished)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_device_moves_tensors() -> None:
    env = ConsensusTorchEnv("time-varying", num_envs=4, max_cycles=8, device="cuda")
    check_env_specs(env)
    td = env.rollout(10, break_when_any_done=False)
    assert td.device.type == "cuda"


def test_importing_the_package_imports_no_torch() -> None:
    code = ("import sys, consensus_env, consensus_env.benchmarl; "
            "print(sorted(m for m in ('torch', 'torchrl', 'tensordict', 'benchmarl') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
