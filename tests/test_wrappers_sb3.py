"""The SB3 parameter-sharing adapter: row layout against the PettingZoo env, seeding,
terminal observations and ``TimeLimit.truncated``, and PPO learning reproducibly."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize

import consensus_env as ce
from consensus_env.errors import InvalidActionError, InvalidParameterError, UnknownParameterError
from consensus_env.wrappers import SharedPolicyVecEnv


def test_is_a_vec_env_with_one_row_per_agent() -> None:
    venv = SharedPolicyVecEnv(num_envs=3, scenario="constant", n_agents=5, max_cycles=10)
    assert isinstance(venv, VecEnv)
    assert venv.num_envs == 15 and venv.batch_size == 3 and venv.n_agents == 5
    assert venv.core.batch_size == 3  # one batched core
    assert venv.observation_space.shape == (9,) and venv.action_space.shape == (1,)
    assert venv.get_attr("max_cycles") == [10] * 15 and venv.env_is_wrapped(object) == [False] * 15
    assert venv.scenario.n_agents == 5 and venv.dt == 0.01 and venv.u_max == 10.0
    venv.set_attr("max_cycles", 12)
    assert venv.max_cycles == 12
    with pytest.raises(InvalidParameterError, match="max_cycles"):
        venv.set_attr("max_cycles", 3, indices=[0])


@pytest.mark.parametrize("kw", [
    {"scenario": "paper-a"}, {"scenario": "constant", "graph": "ring", "n_agents": 6, "prev_action": True},
    {"scenario": "paper-a", "reward": "shared"}])  # (not fused: the two-call path, float32 rewards too)
def test_rows_match_parallel_envs_with_terminal_info(kw: dict[str, Any]) -> None:
    """Env b seeded s + b; at the time limit: terminal_observation + TimeLimit.truncated, reset."""
    b, seed, max_cycles = 2, 5, 4
    venv = SharedPolicyVecEnv(num_envs=b, max_cycles=max_cycles, **kw)
    assert venv.seed(seed) == [5, 6]
    obs = venv.reset()
    pars = [ce.parallel_env(max_cycles=max_cycles, **kw) for _ in range(b)]
    pobs = [p.reset(seed=seed + k)[0] for k, p in enumerate(pars)]
    n = venv.n_agents
    agents = pars[0].possible_agents
    rng = np.random.default_rng(2)
    for step in range(2 * max_cycles + 1):
        for k in range(b):
            np.testing.assert_array_equal(obs[k * n:(k + 1) * n], np.stack([pobs[k][a] for a in agents]))
        act = rng.uniform(-1, 1, (b * n, 1)).astype(np.float32)
        obs, rew, done, infos = venv.step(act)
        assert rew.dtype == np.float32 and done.dtype == bool and len(infos) == b * n
        # a step in which no episode ended returns the one shared read-only all-False array
        assert done.flags.writeable == ((step + 1) % max_cycles == 0)
        for k, p in enumerate(pars):
            po, pr, *_ = p.step({a: act[k * n + i] for i, a in enumerate(agents)})
            np.testing.assert_array_equal(rew[k * n:(k + 1) * n], np.float32([pr[a] for a in agents]))
            finished = (step + 1) % max_cycles == 0
            assert done[k * n:(k + 1) * n].tolist() == [finished] * n
            for i, a in enumerate(agents):
                info = infos[k * n + i]
                if finished:
                    np.testing.assert_array_equal(info["terminal_observation"], po[a])
                    assert info["TimeLimit.truncated"] is True and info["diverged"] is False
                    assert info["t"] == pytest.approx(max_cycles * 0.01)
                else:
                    assert "terminal_observation" not in info
            pobs[k] = p.reset()[0] if finished else po


def test_divergence_is_not_a_time_limit() -> None:
    venv = SharedPolicyVecEnv(num_envs=2, scenario="paper-d", divergence_bound=3.0, max_cycles=500)
    venv.seed(0)
    venv.reset()
    act = np.zeros((6, 1), np.float32)
    act[3:] = 1.0  # only environment 1 is pushed
    for _ in range(200):
        obs, rew, done, infos = venv.step(act)
        if done.any():
            break
    assert done.tolist() == [False] * 3 + [True] * 3
    for row in range(3, 6):
        assert infos[row]["TimeLimit.truncated"] is False and infos[row]["diverged"] is True
        assert np.all(np.isfinite(infos[row]["terminal_observation"]))
    assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rew))
    assert venv.core.t[1] == 0.0 and not venv.core.diverged[1]  # reset in the same step


def test_bad_actions_and_arguments() -> None:
    venv = SharedPolicyVecEnv(num_envs=2)
    venv.reset()
    with pytest.raises(InvalidActionError, match=r"\(6, 1\)"):
        venv.step(np.zeros((5, 1)))
    bad = np.zeros((6, 1))
    bad[4] = np.inf
    with pytest.raises(InvalidActionError, match="environment 1, agent_1"):
        venv.step(bad)
    with pytest.raises(UnknownParameterError, match="flavour"):
        SharedPolicyVecEnv(num_envs=2, flavour=1)
    with pytest.raises(InvalidParameterError, match="num_envs"):
        SharedPolicyVecEnv(num_envs=0)
    with pytest.raises(InvalidParameterError, match="seed"):
        venv.seed(-1)


def _train(seed: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], int]:
    venv = VecMonitor(SharedPolicyVecEnv(num_envs=2, scenario="paper-a", max_cycles=40))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=seed, device="cpu")
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(total_timesteps=384)  # 2 rollouts of 32 steps x 6 rows
    return before, model.policy.state_dict(), len(model.ep_info_buffer)


def test_ppo_learns_reproducibly() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        before, after, episodes = _train(0)
        _, again, _ = _train(0)
    finally:
        torch.set_num_threads(threads)
    changed = [k for k in after if not torch.equal(before[k], after[k])]
    assert changed, "PPO did not update the policy"
    assert all(torch.isfinite(v).all() for v in after.values())
    assert all(torch.equal(after[k], again[k]) for k in after)  # same seed, same parameters
    assert episodes > 0  # VecMonitor saw finished episodes through the adapter's dones


def test_off_policy_and_wrappers_take_the_shared_dones() -> None:
    """SAC's replay buffer, VecNormalize and VecMonitor only read dones: the shared read-only
    all-False array of the steps in which no episode ended goes through them."""
    venv = VecNormalize(VecMonitor(SharedPolicyVecEnv(num_envs=2, scenario="paper-a", max_cycles=10)))
    model = SAC("MlpPolicy", venv, learning_starts=12, batch_size=16, seed=0, device="cpu")
    model.learn(total_timesteps=24 * 6)  # 24 steps of 6 rows: two time limits, gradient steps after 12
    assert model.replay_buffer.dones[:24].sum() == 2 * 6  # the rows of the two time limits
    assert len(model.ep_info_buffer) == 2 * 6


def test_every_action_format_takes_the_same_step() -> None:
    """SB3's own ``(B * n, 1)`` float arrays (the fast path in ``step``), ``(B * n,)``, float64,
    int arrays and nested lists, and ``step_async`` + ``step_wait``: the same observations and rewards."""
    rng = np.random.default_rng(3)
    acts = rng.integers(-1, 2, (20, 6, 1))  # whole numbers, so that every format holds the same values
    formats = {
        "float32 (rows, 1)": lambda a: a.astype(np.float32),
        "float64 (rows, 1)": lambda a: a.astype(np.float64),
        "float32 (rows,)": lambda a: a.reshape(-1).astype(np.float32),
        "int (rows, 1)": lambda a: a,
        "list": lambda a: a.tolist(),
    }
    results = {}
    for name, fmt in [*formats.items(), ("async", formats["float32 (rows, 1)"])]:
        venv = SharedPolicyVecEnv(2, "paper-a")
        venv.seed(5)
        trace = [venv.reset()]
        for a in acts:
            if name == "async":
                venv.step_async(fmt(a))
                obs, rew, _, _ = venv.step_wait()
            else:
                obs, rew, _, _ = venv.step(fmt(a))
            trace += [obs, rew]
        results[name] = trace
    ref = results.pop("float32 (rows, 1)")
    for name, trace in results.items():
        for got, want in zip(trace, ref, strict=True):
            np.testing.assert_array_equal(got, want, err_msg=name)


def test_copies_keep_the_shared_dones_read_only() -> None:
    import copy
    import pickle

    venv = SharedPolicyVecEnv(2, "paper-a", max_cycles=5)
    venv.reset()
    for twin in (copy.deepcopy(venv), pickle.loads(pickle.dumps(venv))):
        _, _, dones, _ = twin.step(np.zeros((6, 1), np.float32))
        assert not dones.flags.writeable and not dones.any()
