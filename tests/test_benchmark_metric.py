"""The primary metric, the reward aligned with it and the scale-free observations, against
independent computations (plain loops over agents and steps)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from consensus_env import metrics
from consensus_env.benchmark import get_task, run_episodes
from consensus_env.envs.batched import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.observations import SCALE_FREE_CLIP, LocalObservation, local_scale
from consensus_env.scenarios import make_scenario


def reference_j(x: np.ndarray, steps: int | None = None) -> float:
    """J of one run ``x (K+1, n)`` by loops, from the definition."""
    k, n = x.shape[0] - 1, x.shape[1]
    mean0 = sum(x[0]) / n
    s0 = math.sqrt(sum((v - mean0) ** 2 for v in x[0]) / n)
    last = k if steps is None else steps
    total = 0.0
    for step in range(1, k + 1):
        row = x[min(step, last)]
        rms = math.sqrt(sum((v - mean0) ** 2 for v in row) / n)
        total += math.log10(1e-4 + min(rms / s0, 1e3))
    return total / k


def test_log_consensus_error_matches_the_definition(rng: np.random.Generator) -> None:
    x = rng.normal(size=(31, 4, 5)) * np.logspace(0, -3, 31)[:, None, None] + rng.normal(size=(1, 4, 1))
    j = metrics.log_consensus_error(x)
    assert j.shape == (4,)
    for b in range(4):
        assert j[b] == pytest.approx(reference_j(x[:, b]), abs=1e-12)
    steps = np.array([30, 3, 1, 17])
    held = metrics.log_consensus_error(x, steps)
    for b in range(4):
        assert held[b] == pytest.approx(reference_j(x[:, b], int(steps[b])), abs=1e-12)
    with pytest.raises(InvalidParameterError, match="steps"):
        metrics.log_consensus_error(x, np.array([0, 1, 2, 3]))


def test_log_consensus_error_is_scale_free_and_bounded(rng: np.random.Generator) -> None:
    x = rng.normal(size=(21, 3, 6))
    j = metrics.log_consensus_error(x)
    for c, b in ((-1.0, 0.0), (10.0, 3.0), (1e-3, -7.0)):
        np.testing.assert_allclose(metrics.log_consensus_error(c * x + b), j, atol=1e-9)
    at_target = np.broadcast_to(x[:1].mean(axis=-1, keepdims=True), x.shape).copy()
    at_target[0] = x[0]
    np.testing.assert_allclose(metrics.log_consensus_error(at_target), -4.0)  # log10(eps)
    far = x.copy()
    far[1:] = 1e9
    np.testing.assert_allclose(metrics.log_consensus_error(far), math.log10(1e-4 + 1e3))


def test_local_scale_and_scale_free_features_by_hand() -> None:
    sc = make_scenario("constant", graph="line", n_agents=4)
    x0 = np.array([[1.0, -2.0, 3.0, 0.5]])
    s = local_scale(sc.graph, x0)
    expect = [math.sqrt((1 + 4) / 2), math.sqrt((1 + 4 + 9) / 3), math.sqrt((4 + 9 + 0.25) / 3),
              math.sqrt((9 + 0.25) / 2)]
    np.testing.assert_allclose(s[0], expect)
    np.testing.assert_allclose(local_scale(sc.graph, -10 * x0), 10 * s)
    ob = LocalObservation(sc.graph, dtype=np.float64, scale_free=True)
    x, r = np.array([[2.0, 1.0, -1.0, 0.0]]), np.array([[0.0, 1.0, 1.0, 2.0]])
    obs = ob.build(x, r, scale=s)
    sl = ob.slices
    for i in range(4):
        assert obs[0, i, 0] == pytest.approx(x[0, i] / s[0, i])
        assert obs[0, i, 1] == pytest.approx(r[0, i] / s[0, i])
        assert obs[0, i, 2] == pytest.approx((x[0, i] - r[0, i]) / s[0, i])
        nbrs = [j for j in (i - 1, i + 1) if 0 <= j < 4]
        got_x = obs[0, i, sl["x_nbr"]][: len(nbrs)]
        got_r = obs[0, i, sl["r_nbr"]][: len(nbrs)]
        np.testing.assert_allclose(got_x, [(x[0, j] - x[0, i]) / s[0, i] for j in nbrs])
        np.testing.assert_allclose(got_r, [(r[0, j] - x[0, i]) / s[0, i] for j in nbrs])
    # positive scaling leaves the features unchanged; huge values saturate at the clip
    np.testing.assert_allclose(ob.build(7 * x, 7 * r, scale=7 * s), obs, atol=1e-12)
    assert np.abs(ob.build(1e9 * x, r, scale=s)[:, :, :3]).max() == SCALE_FREE_CLIP
    with pytest.raises(InvalidParameterError, match="scale"):
        ob.build(x, r)


def test_scale_free_actions_are_scaled_by_the_local_scale() -> None:
    env = BatchedConsensusEnv("constant", batch_size=2, dt=0.05, max_cycles=5, scale_free=True,
                              action_gain=3.0, u_max=1.0)
    env.seed_rows(range(2), [0, 1])
    env.reset_rows(np.arange(2))
    np.testing.assert_allclose(env.obs_scale, local_scale(env.scenario.graph, env.x0))
    x_before = env.core.x.copy()
    a = np.linspace(-1, 1, 20).reshape(2, 10)
    env.step(a)
    u_expected = np.clip(3.0 * env.obs_scale, None, 1.0) * a
    twin = BatchedConsensusEnv("constant", batch_size=2, dt=0.05, max_cycles=5, u_max=1e6)
    twin.seed_rows(range(2), [0, 1])
    twin.reset_rows(np.arange(2))
    np.testing.assert_array_equal(twin.core.x, x_before)
    twin.step(u_expected / 1e6)
    np.testing.assert_allclose(env.core.x, twin.core.x, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("task_id", ["Ring10Sat-v1", "SmallWorld20Links-v1", "SmallWorld20Noisy-v1"])
def test_episode_return_is_minus_k_times_j(task_id: str) -> None:
    """Random actions (some episodes diverge on the saturating task): the undiscounted return of
    the "log_error" reward equals -K J of the recorded states, episode by episode."""
    task = get_task(task_id)
    rng = np.random.default_rng(5)

    class RandomPolicy:
        def reset(self) -> None: ...

        def predict(self, obs: np.ndarray, state: object = None, episode_start: object = None,
                    deterministic: bool = True) -> tuple[np.ndarray, None]:
            return rng.uniform(-1, 1, size=(obs.shape[0], 1)), None

    for interface, factory in (("learner", lambda env: RandomPolicy()), ("controller", None)):
        s = run_episodes(task.make_env_kwargs(interface), factory, task.seeds("test", 8))
        np.testing.assert_allclose(s.episode_return, -task.max_cycles * s.primary, rtol=1e-12, atol=1e-9)
    zero = run_episodes(task.make_env_kwargs("controller"), None, task.seeds("test", 8))
    if task_id == "Ring10Sat-v1":
        assert zero.diverged.any() and (zero.steps[zero.diverged] < task.max_cycles).all()


def test_j_of_run_episodes_is_the_metric_of_an_independent_rollout() -> None:
    """run_episodes' J equals reference_j of a trajectory stepped by hand through the env."""
    task = get_task("Ring10TV-v1")
    kw = task.make_env_kwargs("controller")
    s = run_episodes(kw, None, [11, 12])
    for b, seed in enumerate((11, 12)):
        env = BatchedConsensusEnv(batch_size=1, **kw)
        env.seed_rows([0], [seed])
        env.reset_rows(np.arange(1))
        xs = [env.core.x[0].copy()]
        for _ in range(task.max_cycles):
            env.step(np.zeros((1, env.n)))
            xs.append(env.core.x[0].copy())
        assert s.primary[b] == pytest.approx(reference_j(np.array(xs)), abs=1e-12)


def test_return_ranking_equals_metric_ranking_over_the_baselines() -> None:
    """zero, fixed-gain, adaptive, adaptive-tuned, oracle and a scripted linear scale-free policy
    on the same test seeds: ordering them by mean episode return or by mean J gives one order."""
    from test_benchmark_tasks import LinearScaleFree

    from baselines.tuned import baseline_factory

    task = get_task("Ring10TV-v1")
    seeds = task.seeds("test", 8)
    mean_return, mean_j = {}, {}
    for name in ("zero", "fixed-gain", "adaptive", "adaptive-tuned", "oracle", "scripted"):
        if name == "scripted":
            s = run_episodes(task.make_env_kwargs("learner"), LinearScaleFree, seeds)
        else:
            s = run_episodes(task.make_env_kwargs("controller"), baseline_factory(name, task), seeds)
        mean_return[name], mean_j[name] = float(s.episode_return.mean()), float(s.primary.mean())
    by_return = sorted(mean_return, key=lambda p: -mean_return[p])
    by_metric = sorted(mean_j, key=lambda p: mean_j[p])
    assert by_return == by_metric
    assert len(set(mean_j.values())) == len(mean_j)  # no ties: the order is the test


def test_scales_and_spreads_do_not_overflow() -> None:
    x = np.array([[1e300, -1e300, 1e300, 0.5], [1.0, 2.0, 3.0, 4.0]])
    with np.errstate(over="raise", invalid="raise"):
        r = metrics.rms(x)
        s = local_scale(make_scenario("constant", graph="ring", n_agents=4).graph, x)
    assert r[0] == pytest.approx(math.sqrt(3 / 4) * 1e300)
    assert r[1] == math.sqrt(np.mean(x[1] ** 2))  # the plain formula where nothing overflows
    assert s[0, 3] == pytest.approx(math.sqrt(2 / 3) * 1e300) and np.all(np.isfinite(s))


def test_effort_and_peak_input_are_the_applied_inputs_integrals() -> None:
    """``score``'s effort ``int mean_i u_i^2 dt / s0^2`` and peak ``max |u_i| / s0`` against an
    independent computation: the fixed-gain law recomputed from the recorded states on the controller
    interface, and a constant action through the scale-free mapping ``u_i = min(10 s_i, u_max) a``
    (``s_i`` recomputed from ``x0`` by hand) on the learner interface."""
    from baselines.tuned import baseline_factory
    from consensus_env.benchmark import get_task
    from consensus_env.benchmark.rollout import score
    from consensus_env.envs.batched import BatchedConsensusEnv
    from consensus_env.simulate import record

    task = get_task("Ring10Sat-v1")  # u_max = 1 binds
    seeds = task.seeds("test", 4)
    env = BatchedConsensusEnv(batch_size=4, **task.make_env_kwargs("controller"))
    env.seed_rows(range(4), seeds)
    env.reset_rows(np.arange(4))
    k = 5.0
    traj = record(env, baseline_factory("fixed-gain", task)(env), seeds=seeds)
    s = score(traj)
    x, r = traj.x[:-1], traj.r[:-1]  # the states each held input was computed from
    u = np.clip(-k * (x - r), -env.u_max, env.u_max)
    live = np.arange(traj.x.shape[0] - 1)[:, None] < traj.steps[None, :]
    u = np.where(live[:, :, None], u, 0.0)
    x0 = traj.x[0]
    s0 = np.sqrt(np.mean((x0 - x0.mean(axis=1, keepdims=True)) ** 2, axis=1))
    np.testing.assert_allclose(s.effort, np.sum(np.mean(u**2, axis=2), axis=0) * task.dt / s0**2, rtol=1e-9)
    np.testing.assert_allclose(s.peak_input, np.max(np.abs(u), axis=(0, 2)) / s0, rtol=1e-12)

    learner = BatchedConsensusEnv(batch_size=4, **task.make_env_kwargs("learner"))
    learner.seed_rows(range(4), seeds)
    learner.reset_rows(np.arange(4))
    x0 = learner.x0.copy()
    nbr = [[i, (i - 1) % 10, (i + 1) % 10] for i in range(10)]  # the ring's closed neighbourhoods
    si = np.sqrt(np.stack([np.mean(x0[:, idx] ** 2, axis=1) for idx in nbr], axis=1))
    gain = np.minimum(10.0 * si, 1.0)

    class Constant:
        def reset(self) -> None: ...

        def predict(self, obs, state=None, episode_start=None, deterministic=True):  # type: ignore[no-untyped-def]
            return np.full((obs.shape[0], 1), 0.3), None

    t = score(record(learner, Constant(), seeds=seeds))
    s0 = np.sqrt(np.mean((x0 - x0.mean(axis=1, keepdims=True)) ** 2, axis=1))
    held = t.steps * task.dt  # (a diverged row holds no input after its end)
    np.testing.assert_allclose(t.effort, np.mean((0.3 * gain) ** 2, axis=1) * held / s0**2, rtol=1e-9)
    np.testing.assert_allclose(t.peak_input, np.max(0.3 * gain, axis=1) / s0, rtol=1e-12)
