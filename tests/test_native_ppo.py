"""training.native: GAE and the running statistics against independent computations, the saved
policy's numpy forward against the torch actor, the recurrent replay against the rollout,
determinism, the config's checks, and a real (small) learning run on Ring10-v1."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from consensus_env.benchmark import get_task  # noqa: E402
from consensus_env.errors import InvalidParameterError, UnknownParameterError  # noqa: E402
from consensus_env.policies import load_policy, save_policy  # noqa: E402
from training.native import PPOConfig, train  # noqa: E402
from training.native.envs import global_features  # noqa: E402
from training.native.gae import gae  # noqa: E402
from training.native.learner import PPOLearner  # noqa: E402
from training.native.normalize import ObsNormalizer, RunningMoments, ValueNorm  # noqa: E402
from training.native.policy import export_policy  # noqa: E402
from training.native.trainer import make_env, row_seed_base  # noqa: E402
from training.policies import bind_factory  # noqa: E402
from training.scoring import policy_j  # noqa: E402

TASK = get_task("Ring10-v1")
TINY = PPOConfig(num_envs=4, rollout_steps=16, minibatch=160, epochs=2, hidden=(16, 16), norm_obs=True)
TINY_GRU = PPOConfig(num_envs=4, rollout_steps=16, minibatch=64, epochs=2, hidden=(16,), recurrent="gru",
                     gru_size=8, seq_len=8, norm_obs=True)


# ---------------------------------------------------------------------------- GAE and statistics
def test_gae_equals_the_discounted_sum_of_td_errors() -> None:
    rng = np.random.default_rng(0)
    t_len, rows, gamma, lam = 9, 5, 0.97, 0.9
    rewards, values = rng.normal(size=(t_len, rows)), rng.normal(size=(t_len, rows))
    last = rng.normal(size=rows)
    dones = rng.random((t_len, rows)) < 0.2
    adv, ret = gae(rewards, values, dones, last, gamma, lam)
    for r in range(rows):  # A_t = sum_k (gamma lam)^k delta_{t+k}, up to the episode's end
        nxt = np.append(values[1:, r], last[r])
        for t in range(t_len):
            total, weight = 0.0, 1.0
            for k in range(t, t_len):
                delta = rewards[k, r] + (0.0 if dones[k, r] else gamma * nxt[k]) - values[k, r]
                total += weight * delta
                if dones[k, r]:
                    break
                weight *= gamma * lam
            assert adv[t, r] == pytest.approx(total, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(ret, adv + values, rtol=0, atol=0)


def test_running_moments_equal_numpy_over_all_batches() -> None:
    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(k, 4)) for k in (1, 7, 300, 2)]
    m = RunningMoments((4,))
    for b in batches:
        m.update(b)
    allx = np.concatenate(batches)
    np.testing.assert_allclose(m.mean, allx.mean(axis=0), rtol=1e-13)
    np.testing.assert_allclose(m.var, allx.var(axis=0), rtol=1e-12)
    assert m.count == len(allx)


def test_value_norm_and_obs_normalizer_use_the_running_statistics() -> None:
    rng = np.random.default_rng(2)
    returns = [rng.normal(-40.0, 15.0, size=(6, 8)) for _ in range(3)]
    vn = ValueNorm(enabled=True)
    for r in returns:
        vn.update(r)
    allr = np.concatenate([r.reshape(-1) for r in returns])
    std = np.sqrt(allr.var() + ValueNorm.EPS)
    x = rng.normal(size=10)
    np.testing.assert_allclose(vn.normalize(x), (x - allr.mean()) / std, rtol=1e-12)
    np.testing.assert_allclose(vn.denormalize(vn.normalize(x)), x, rtol=1e-12)
    off = ValueNorm(enabled=False)
    off.update(allr)
    np.testing.assert_array_equal(off.normalize(x), x)
    obs = rng.normal(5.0, 3.0, size=(50, 3))
    on = ObsNormalizer(3, clip=1.5, enabled=True)
    on.update(obs)
    want = np.clip((obs - obs.mean(0)) / np.sqrt(obs.var(0) + 1e-8), -1.5, 1.5)
    np.testing.assert_allclose(on(obs), want.astype(np.float32), rtol=1e-6)
    assert on.spec() == {"clip": 1.5, "eps": 1e-8} and set(on.weights()) == {"obs_mean", "obs_var"}


# ---------------------------------------------------------------------------- networks, policy file
def learner_of(config: PPOConfig, seed: int = 0) -> PPOLearner:
    env = make_env(TASK, config)
    base = row_seed_base(TASK, seed, env.batch_size, None)
    env.engine.seed_rows(range(env.batch_size), list(range(base, base + env.batch_size)))
    return PPOLearner(config, env, seed)


@pytest.mark.parametrize("config", [TINY, TINY_GRU], ids=["mlp", "gru"])
def test_saved_policy_forward_equals_the_torch_actor(config: PPOConfig, tmp_path) -> None:
    learner = learner_of(config)
    learner.update(learner.collect(), config.lr)  # statistics and weights away from their start
    saved = export_policy(learner, task=TASK, env_kwargs=None, seed=0, agent_steps=1)
    loaded = load_policy(save_policy(tmp_path / "p", saved.spec, saved.weights))
    rng = np.random.default_rng(4)
    raw = rng.normal(0.0, 2.0, size=(6, 40, learner.obs_size)).astype(np.float32)  # (steps, rows, S)
    starts = np.zeros((6, 40), dtype=bool)
    starts[3, ::3] = True
    h = torch.zeros(40, config.gru_size)
    state = None
    for k in range(6):
        with torch.no_grad():
            x = torch.from_numpy(learner.obs_norm(raw[k]))
            if learner.recurrent:
                h = h * torch.from_numpy(~starts[k]).float()[:, None]
                mean, h = learner.actor.net.step(x, h)
            else:
                mean = learner.actor.net(x)
        if state is not None:
            state = np.where(starts[k][:, None], 0.0, state)
        a, state = loaded.forward(raw[k], state)
        np.testing.assert_allclose(a, np.clip(mean.numpy(), -1, 1), rtol=1e-5, atol=1e-6)


def test_the_policy_acts_in_the_task_as_it_trained() -> None:
    """The bound saved policy's actions on the task's env equal the torch actor's on the learner's
    own (re-padded, normalised) inputs: learner and residual interfaces, more neighbour slots, GRU."""
    small = PPOConfig(num_envs=2, rollout_steps=8, minibatch=80, hidden=(8,), norm_obs=True)
    for config in (replace(small, max_degree=5), replace(small, residual=True),
                   replace(small, recurrent="gru", gru_size=4, seq_len=8)):
        learner = learner_of(config)
        learner.update(learner.collect(), config.lr)
        saved = export_policy(learner, task=TASK, env_kwargs=None, seed=0, agent_steps=1)
        factory, interface = bind_factory(saved, TASK)
        from consensus_env.envs.batched import BatchedConsensusEnv

        env = BatchedConsensusEnv(batch_size=3, **TASK.make_env_kwargs(interface))
        env.seed_rows(range(3), [7, 8, 9])
        env.reset_rows(np.arange(3))
        controller = factory(env)
        controller.reset()
        obs = env.observe().reshape(30, -1)
        starts = np.ones(30, dtype=bool)
        actions, _ = controller.predict(obs, episode_start=starts)
        if config.residual:
            iface = controller.interface
            iface.reset()
            feats = iface.features(obs, starts)
            want = iface.compose(torch_action(learner, feats))
        else:
            want = torch_action(learner, obs)
        np.testing.assert_allclose(actions.reshape(-1), want, rtol=1e-5, atol=1e-6)
        assert saved.spec.observation.max_degree == max(config.max_degree, 2)


def torch_action(learner: PPOLearner, obs: np.ndarray) -> np.ndarray:
    """``clip(mean)`` of the learner's torch actor on env observations ``obs`` (its own inputs), at
    an episode start (a zero recurrent state)."""
    net = learner.actor.net
    with torch.no_grad():
        x = learner.actor_input(obs)
        mean = net.step(x, torch.zeros(len(x), net.cell_size))[0] if learner.recurrent else net(x)
        return np.clip(mean.squeeze(-1).numpy(), -1.0, 1.0)


def test_recurrent_replay_reproduces_the_rollout_and_resets_at_episode_starts() -> None:
    config = PPOConfig(num_envs=2, rollout_steps=24, minibatch=48, epochs=1, hidden=(8,), recurrent="gru",
                       gru_size=6, seq_len=8)
    task_kwargs = dict(TASK.make_env_kwargs("learner"), max_cycles=5)  # episodes end inside the rollout
    from consensus_env.envs.batched import BatchedConsensusEnv
    from training.native.envs import LearnerEnv

    env = LearnerEnv(BatchedConsensusEnv(batch_size=2, agent_rows=True, **task_kwargs))
    env.engine.seed_rows(range(2), [5, 6])
    learner = PPOLearner(config, env, 0)
    r = learner.collect()
    assert r.starts[0].all() and r.starts[5].all() and not r.starts[6].any()
    rows, length = env.rows, config.seq_len
    with torch.no_grad():
        for c in range(config.rollout_steps // length):
            sl = slice(c * length, (c + 1) * length)
            mean = learner.actor.net.sequence(r.obs[sl].transpose(0, 1), r.h_actor[c],
                                              torch.from_numpy(r.starts[sl].T)).squeeze(-1).T
            logp = learner.actor.log_prob(r.actions[sl], mean).numpy()
            np.testing.assert_allclose(logp, r.logp[sl].numpy(), rtol=1e-5, atol=1e-5)
        # the first step of an episode acts as a fresh start (zero state)
        fresh = learner.actor.net.step(r.obs[10], torch.zeros(rows, config.gru_size))[0].squeeze(-1)
        np.testing.assert_allclose(learner.actor.log_prob(r.actions[10], fresh).numpy(), r.logp[10].numpy(),
                                   rtol=1e-5, atol=1e-5)
        assert r.starts[10].all()


def test_global_features_are_the_log_error_term_and_time() -> None:
    config = TINY
    learner = learner_of(config)
    eng = learner.env.engine
    _, rewards, *_ = learner.env.step(np.zeros(learner.env.rows, dtype=np.float32))
    g = global_features(eng)
    np.testing.assert_allclose(g[:, 0], -rewards.reshape(eng.batch_size, -1)[:, 0], rtol=1e-6)
    np.testing.assert_allclose(g[:, 1], TASK.dt / TASK.horizon, rtol=1e-6)


# ---------------------------------------------------------------------------- runs
@pytest.mark.parametrize("config", [TINY, TINY_GRU, PPOConfig(num_envs=2, rollout_steps=8, minibatch=80,
                                                                hidden=(8,), residual=True, max_degree=4)],
                         ids=["mlp", "gru", "residual"])
def test_same_seed_same_weights_bit_for_bit(config: PPOConfig, tmp_path) -> None:
    per = config.num_envs * 10 * config.rollout_steps
    a = train(TASK, config, seed=1, agent_steps=2 * per, out=tmp_path / "a")
    b = train(TASK, config, seed=1, agent_steps=2 * per, out=tmp_path / "b")
    c = train(TASK, config, seed=2, agent_steps=per)
    pa, pb = load_policy(a["policy"]), load_policy(b["policy"])
    assert pa.weights.keys() == pb.weights.keys()
    for k in pa.weights:
        np.testing.assert_array_equal(pa.weights[k], pb.weights[k])
    assert a["iterations"] == 2 and c["row_seed_base"] == TASK.train_seeds[0] + 2000
    spec = pa.spec
    assert spec.task == TASK.id and spec.definition_hash == TASK.definition_hash()
    assert spec.origin == {"framework": "native", "algo": "ppo" if config.recurrent == "none" else "ppo-gru",
                           "seed": 1, "agent_steps": a["agent_steps"]}
    if config.residual:
        assert spec.interface == "residual" and spec.observation.extras == ("base_action",)
        assert spec.residual == {"base": "adaptive-tuned", "bound": config.residual_bound}
        assert spec.observation.max_degree == 4 and spec.observation.size == 3 + 3 * 4 + 2 + 1
    else:
        assert spec.interface == "learner" and spec.observation.size == 3 + 3 * 2 + 2
    assert spec.network.cell == (None if config.recurrent == "none" else "gru")


def test_a_run_without_a_task_names_its_env_options() -> None:
    from consensus_env.envs.batched import BatchedConsensusEnv
    from training.native import train_policy

    kw = {"scenario": "constant", "dt": 0.05, "max_cycles": 20, "prev_action": True, "reward": "log_error"}
    policy, s = train_policy(kw, TINY, seed=3, agent_steps=1, train_seeds=(500, 10_000))
    assert s["task"] is None and s["row_seed_base"] == 500 + 3 * 1000 and s["iterations"] == 1
    spec = policy.spec
    assert spec.task is None and spec.definition_hash is None and spec.observation.scale_free is False
    assert spec.scenario == {**kw, "dt": 0.05, "max_cycles": 20}
    env = BatchedConsensusEnv(batch_size=2, **kw)
    env.reset_rows(np.arange(2))
    actions, _ = policy.bind(env).predict(env.observe().reshape(20, -1))
    assert actions.shape == (20, 1) and np.all(np.abs(actions) <= 1)
    with pytest.raises(InvalidParameterError, match="seed"):
        train_policy(kw, TINY, seed=10, agent_steps=1, train_seeds=(500, 10_000))


def test_curve_points_and_target() -> None:
    calls = []

    def evaluate(policy) -> float:
        calls.append(policy.spec.origin["agent_steps"])
        return float(len(calls))

    per = TINY.num_envs * 10 * TINY.rollout_steps
    s = train(TASK, TINY, seed=0, agent_steps=5 * per, curve_points=[0, per, per + 1, 3 * per],
              evaluate=evaluate, target=3.0)
    assert [p["agent_steps"] for p in s["curve"]] == [0, per, 2 * per] == calls
    assert s["iterations"] == 2 and [p["value"] for p in s["curve"]] == [1.0, 2.0, 3.0]
    assert s["curve"][0]["wall_s"] == 0.0 and s["curve"][2]["wall_s"] == s["wall_s"]
    assert s["stats"]["lr"] == TINY.lr
    annealed = train(TASK, replace(TINY, lr_anneal=True), seed=0, agent_steps=4 * per)
    assert annealed["iterations"] == 4 and annealed["stats"]["lr"] == pytest.approx(TINY.lr * (1 - 3 / 4))


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(InvalidParameterError, match="lr"):
        PPOConfig(lr=0.0).validate()
    with pytest.raises(InvalidParameterError, match="seq_len"):
        PPOConfig(recurrent="gru", hidden=(64,), rollout_steps=10, seq_len=4).validate()
    with pytest.raises(InvalidParameterError, match="recurrent"):
        PPOConfig(recurrent="lstm").validate()
    with pytest.raises(InvalidParameterError, match="num_envs"):
        PPOConfig(num_envs=1001).validate()
    with pytest.raises(UnknownParameterError):
        PPOConfig.from_dict({"learning_rate": 1e-3})
    assert PPOConfig.from_dict(PPOConfig().to_dict()) == PPOConfig()
    with pytest.raises(InvalidParameterError, match="agent_steps"):
        train(TASK, TINY, seed=0, agent_steps=0)
    with pytest.raises(InvalidParameterError, match="seed"):
        train(TASK, TINY, seed=10_000, agent_steps=1)
    with pytest.raises(InvalidParameterError, match="evaluate"):
        train(TASK, TINY, seed=0, agent_steps=1, curve_points=[0])
    with pytest.raises(InvalidParameterError, match="residual"):
        train(TASK.make_env_kwargs("learner"), PPOConfig(residual=True), seed=0, agent_steps=1)


def test_a_short_run_improves_validation_j() -> None:
    """A real learning check: 200k agent-steps on Ring10-v1 lower the validation J of the initial policy."""
    seeds = TASK.seeds("validation", 16)
    s = train(TASK, PPOConfig(), seed=0, agent_steps=200_000, curve_points=[0, 200_000],
              evaluate=lambda policy: policy_j(policy, TASK, seeds))
    j_start, j_end = (p["value"] for p in s["curve"])
    assert j_end < j_start - 0.1, (j_start, j_end)


# ---------------------------------------------------------------------------- time to score
def test_time_to_score_command_and_table(tmp_path, capsys) -> None:
    import json

    from training.perf.time_to_score import format_report, main

    out = tmp_path / "t.json"
    assert main(["--cap", "1", "--every", "1", "--validation-seeds", "2", "--learners", "ppo",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    (r,) = data["results"]
    assert r["learner"] == "ppo" and r["total_agent_steps"] == 5120 and len(r["curve"]) == 1
    assert set(r["curve"][0]) == {"agent_steps", "wall_s", "cpu_s", "value"}
    assert "ppo" in capsys.readouterr().out
    curve = [{"agent_steps": 10, "wall_s": 1.0, "cpu_s": 1.0, "value": 0.9}]
    row = {"curve": curve, "agent_steps": 10, "wall_s": 8.0, "cpu_s": 6.0, "total_agent_steps": 10,
           "total_wall_s": 8.0, "total_cpu_s": 6.0, "eval_s": 0.1}
    text = format_report({"args": data["args"], "results": [{**row, "learner": "ppo"},
                                                            {**row, "learner": "native-ppo", "wall_s": 2.0,
                                                             "cpu_s": 1.5, "agent_steps": 20}]})
    assert "wall-clock 4.0x, CPU 4.0x, agent-steps 0.50x" in text
    assert main(["--task", "nope"]) == 2
    assert main(["--every", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    prog = "python -m training.perf.time_to_score: error:"
    assert len(err) == 2 and all(line.startswith(prog) for line in err)
