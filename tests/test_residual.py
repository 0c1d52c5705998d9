"""consensus_env.wrappers.residual: the residual closed loop against the base controller and an
independent composition, the features against the learner interface's own observations, and
the training env's episodes against the evaluation's."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.tuned import baseline_factory
from consensus_env.benchmark import get_task, run_episodes
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.wrappers.residual import ResidualEnv, ResidualInterface, ResidualPolicy

TASK = get_task("Ring10-v1")
SEEDS = [1_000_000, 1_000_001, 1_000_002]
BOUND = 0.5


class Constant:
    """A learned policy that always answers ``value`` (and counts its calls)."""

    def __init__(self, value: float) -> None:
        self.value = value
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        return np.full((observation.shape[0], 1), self.value), state


def base_of(env):
    return baseline_factory("adaptive-tuned", TASK)(env)


def engine(seeds=SEEDS, interface="controller"):
    env = BatchedConsensusEnv(batch_size=len(seeds), **TASK.make_env_kwargs(interface))
    env.seed_rows(range(len(seeds)), list(seeds))
    env.reset_rows(np.arange(len(seeds)))
    return env


def iface_of(env):
    return ResidualInterface(env, base_of(env), **residual_kwargs())


def residual_kwargs():
    return {"bound": BOUND, "action_gain": TASK.action_gain, "prev_action": TASK.prev_action,
            "time_feature": TASK.time_feature}


def states_under(policy_of, steps=TASK.max_cycles):
    """The states ``(steps + 1, B, n)`` of the controller-interface engine under ``policy_of(env)``."""
    env = engine()
    policy = policy_of(env)
    policy.reset()
    xs = [env.core.x.copy()]
    for k in range(steps):
        obs = env.observe().reshape(env.batch_size * env.n, -1)
        a, _ = policy.predict(obs, episode_start=np.full(obs.shape[0], k == 0), deterministic=True)
        env.step(np.asarray(a).reshape(env.batch_size, env.n))
        xs.append(env.core.x.copy())
    return np.stack(xs)


def test_zero_correction_is_the_base_controller_bit_for_bit() -> None:
    base = states_under(base_of)
    residual = states_under(lambda env: ResidualPolicy(iface_of(env), Constant(0.0)))
    np.testing.assert_array_equal(residual, base)
    kw = TASK.make_env_kwargs("controller")
    a = run_episodes(kw, base_of, SEEDS)
    b = run_episodes(kw, lambda env: ResidualPolicy(iface_of(env), Constant(0.0)),
                     SEEDS)
    for field in ("primary", "final_error", "ise", "episode_return", "steps"):
        np.testing.assert_array_equal(getattr(b, field), getattr(a, field))


def test_constant_correction_equals_an_independent_composition() -> None:
    c = 0.3

    def independent(env):
        base = base_of(env)

        class Composed:
            def reset(self):
                base.reset()

            def predict(self, obs, state=None, episode_start=None, deterministic=True):
                a_base, _ = base.predict(obs, episode_start=episode_start)
                u = np.asarray(a_base).reshape(-1) * env.u_max  # the base controller's input
                s = env.obs_scale.reshape(-1)
                u = np.clip(u + BOUND * TASK.action_gain * s * c, -env.u_max, env.u_max)
                return (u / env.u_max).reshape(-1, 1), state
        return Composed()

    want = states_under(independent, steps=60)
    got = states_under(lambda env: ResidualPolicy(iface_of(env), Constant(c)),
                       steps=60)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-12 * np.abs(want).max())
    assert not np.allclose(got, states_under(base_of, steps=60))  # the correction acts


def test_features_are_the_learner_interface_observations_plus_the_base_action() -> None:
    ctrl, learner = engine(), engine(interface="learner")
    iface = ResidualInterface(ctrl, base_of(ctrl), **residual_kwargs())
    rows = ctrl.batch_size * ctrl.n
    iface.reset()
    feats = iface.features(ctrl.observe().reshape(rows, -1), np.ones(rows, dtype=bool))
    want = learner.observe().reshape(rows, -1)
    assert feats.dtype == np.float32 and feats.shape == (rows, want.shape[1] + 1)
    np.testing.assert_allclose(feats[:, :-1], want, rtol=1e-6, atol=1e-6)
    # the base action in units of the learner's action: u_base / (action_gain s_i)
    probe = base_of(ctrl)
    probe.reset()
    a_base, _ = probe.predict(ctrl.observe().reshape(rows, -1), episode_start=np.ones(rows, dtype=bool))
    expected = np.asarray(a_base).reshape(-1) * ctrl.u_max / (TASK.action_gain * ctrl.obs_scale.reshape(-1))
    np.testing.assert_allclose(feats[:, -1], np.clip(expected, -1e3, 1e3), rtol=1e-6)
    # one step later: prev_action is the learner's own (clipped) action, time is t / T
    ctrl.step(iface.compose(np.full(rows, 2.0)).reshape(ctrl.batch_size, ctrl.n))
    feats = iface.features(ctrl.observe().reshape(rows, -1))
    sl = iface.observation_builder.slices
    np.testing.assert_array_equal(feats[:, sl["prev_u"].start], 1.0)
    np.testing.assert_allclose(feats[:, sl["time"].start], TASK.dt / TASK.horizon, rtol=1e-6)


def test_training_env_returns_match_the_evaluated_episodes() -> None:
    """ResidualEnv under a constant correction: each row's first episode return is the return
    run_episodes measures for ResidualPolicy on the same seeds, and rows restart by themselves."""
    c = -0.2
    env = BatchedConsensusEnv(batch_size=len(SEEDS), agent_rows=True, **TASK.make_env_kwargs("controller"))
    env.seed_rows(range(len(SEEDS)), list(SEEDS))
    renv = ResidualEnv(env, base_of(env), **residual_kwargs())
    obs = renv.reset()
    assert obs.shape == (renv.rows, renv.size)
    total = np.zeros(len(SEEDS))
    for k in range(TASK.max_cycles):
        obs, rewards, _, _, done = renv.step(np.full(renv.rows, c))
        total += rewards.reshape(len(SEEDS), -1).mean(axis=1)
        assert done.all() == (k == TASK.max_cycles - 1)
    scores = run_episodes(TASK.make_env_kwargs("controller"),
                          lambda e: ResidualPolicy(iface_of(e), Constant(c)), SEEDS)
    np.testing.assert_allclose(total, scores.episode_return, rtol=1e-12)
    np.testing.assert_array_equal(env.steps, 0)  # restarted
    np.testing.assert_array_equal(obs[:, renv.observation_builder.slices["prev_u"].start], 0.0)


def test_bad_use_is_refused() -> None:
    learner_env = engine(interface="learner")
    with pytest.raises(InvalidParameterError, match="controller interface"):
        ResidualInterface(learner_env, object(), **residual_kwargs())
    ctrl = engine()
    with pytest.raises(InvalidParameterError, match="base"):
        ResidualInterface(ctrl, None, **residual_kwargs())
    with pytest.raises(InvalidParameterError, match="bound"):
        ResidualInterface(ctrl, base_of(ctrl), **{**residual_kwargs(), "bound": -1.0})
    iface = ResidualInterface(ctrl, base_of(ctrl), **residual_kwargs())
    with pytest.raises(InvalidParameterError, match="features"):
        iface.compose(np.zeros(30))
    with pytest.raises(InvalidParameterError, match="observation"):
        iface.features(np.zeros((7, 9)))
    iface.features(ctrl.observe().reshape(30, -1))
    with pytest.raises(InvalidParameterError, match="actions"):
        iface.compose(np.zeros(29))
