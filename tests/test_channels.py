"""Imperfect neighbour information: delays shift by exactly d steps, the noise has the documented
std and comes from the seeded generator, quantisation is exact, and simulate sees what the env
shows."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import stats

from baselines import AdaptiveController, make_context
from consensus_env.channels import Channel
from consensus_env.envs.gym_env import ConsensusGymEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.graphs import make_graph
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import make_scenario
from consensus_env.simulate import simulate


def rollout(env: ConsensusGymEnv, steps: int, seed: int, action_seed: int = 0
            ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Observations ``(n, S)`` and the true ``x, r (n,)`` at reset and after each step."""
    obs, _ = env.reset(seed=seed)
    n = env.scenario.n_agents
    rng = np.random.default_rng(action_seed)
    os_, xs, rs = [obs.reshape(n, -1)], [env.core.x[0].copy()], [env.core.r[0].copy()]
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-0.5, 0.5, n))
        os_.append(obs.reshape(n, -1))
        xs.append(env.core.x[0].copy())
        rs.append(env.core.r[0].copy())
    return os_, xs, rs


@pytest.mark.parametrize("d", [1, 3])
def test_delay_shifts_neighbour_values_by_exactly_d_steps(d: int) -> None:
    env = ConsensusGymEnv("constant", graph="small-world", n_agents=8, delay_steps=d, obs_dtype=np.float64,
                          max_cycles=100)
    g, sl = env.scenario.graph, env.obs_slices
    table = np.where(g.neighbor_table >= 0, g.neighbor_table, 0)
    live = g.neighbor_table >= 0
    for episode in range(2):  # the second episode must not hear the first one
        obs, xs, rs = rollout(env, 12, seed=5 + episode)
        for k, o in enumerate(obs):
            j = max(k - d, 0)  # before d steps: the initial values
            assert np.array_equal(o[:, sl["x_nbr"]], np.where(live, xs[j][table], 0.0)), k
            assert np.array_equal(o[:, sl["r_nbr"]], np.where(live, rs[j][table], 0.0)), k
            assert np.array_equal(o[:, 0], xs[k]) and np.array_equal(o[:, 2], xs[k] - rs[k])  # own: now
            assert np.array_equal(o[:, sl["mask"]], live.astype(float))
        assert not np.array_equal(xs[0], xs[d])  # the shift is visible


def test_delay_with_link_failures_masks_the_delayed_values() -> None:
    env = ConsensusGymEnv("constant", n_agents=6, delay_steps=2, link_model="bernoulli", link_drop_prob=0.4,
                          obs_dtype=np.float64)
    obs, xs, _ = rollout(env, 10, seed=1)
    g, sl = env.scenario.graph, env.obs_slices
    table = np.where(g.neighbor_table >= 0, g.neighbor_table, 0)
    dropped = 0
    for k, o in enumerate(obs):
        mask = o[:, sl["mask"]]
        dropped += int((mask == 0).sum())
        assert np.array_equal(o[:, sl["x_nbr"]], xs[max(k - 2, 0)][table] * mask)
    assert dropped > 5


def test_noise_has_the_documented_std_and_comes_from_the_seeded_generator() -> None:
    sigma, sigma_o = 0.1, 0.05
    kw: dict[str, Any] = {"graph": "ring", "n_agents": 10, "obs_noise_std": sigma, "own_noise_std": sigma_o,
                          "obs_dtype": np.float64, "max_cycles": 500}
    env = ConsensusGymEnv("constant", **kw)
    obs, xs, rs = rollout(env, 300, seed=3)
    g, sl = env.scenario.graph, env.obs_slices
    table = g.neighbor_table
    nx_, nr_, no_ = [], [], []
    for o, x, r in zip(obs, xs, rs, strict=True):
        nx_.append((o[:, sl["x_nbr"]] - x[table]).ravel())
        nr_.append((o[:, sl["r_nbr"]] - r[table]).ravel())
        no_.append(o[:, 0] - x)
        assert np.allclose(o[:, 2], o[:, 0] - r, atol=1e-15)  # e = measured x - exact r
        assert np.array_equal(o[:, 1], r)  # own reference exact
    samples = ((np.concatenate(nx_), sigma), (np.concatenate(nr_), sigma), (np.concatenate(no_), sigma_o))
    for noise, s in samples:
        n = noise.size
        assert abs(noise.mean()) < 4.5 * s / np.sqrt(n)
        assert abs(noise.std() - s) < 4.5 * s / np.sqrt(2 * n)
        assert stats.kstest(noise / s, "norm").pvalue > 1e-4
    a, b = np.concatenate(nx_), np.concatenate(nr_)
    assert abs(np.corrcoef(a, b)[0, 1]) < 4.5 / np.sqrt(a.size)  # independent x and r noise
    # the same seed gives the same noise; another seed another; observe() does not redraw
    again, _, _ = rollout(ConsensusGymEnv("constant", **kw), 300, seed=3)
    assert all(np.array_equal(p, q) for p, q in zip(obs, again, strict=True))
    other, _, _ = rollout(ConsensusGymEnv("constant", **kw), 5, seed=4)
    assert not np.array_equal(other[1], obs[1])
    eng = env._engine
    assert np.array_equal(eng.observe(), eng.observe())


def test_quantisation_is_exact() -> None:
    q = 0.25
    env = ConsensusGymEnv("constant", n_agents=6, quantisation_step=q, obs_dtype=np.float64,
                          x0_range=(-3.0, 3.0))
    obs, xs, rs = rollout(env, 30, seed=2)
    g, sl = env.scenario.graph, env.obs_slices
    table = g.neighbor_table
    for o, x, r in zip(obs, xs, rs, strict=True):
        for name, v in (("x_nbr", x[table]), ("r_nbr", r[table])):
            got = o[:, sl[name]]
            want = np.array([[q * round(float(val) / q) for val in row] for row in v])  # Python's round
            assert np.array_equal(got, want)
            assert np.all(np.abs(got - v) <= q / 2)
            assert np.array_equal(got / q, np.round(got / q))  # exact multiples
        assert np.array_equal(o[:, 0], x)  # own state not quantised
    assert len({float(v) for o in obs for v in o[:, sl["x_nbr"]].ravel()}) > 3


def test_channel_with_nothing_to_do_leaves_observations_bit_identical() -> None:
    g = make_graph("small-world", 9)
    builder = LocalObservation(g, dtype=np.float64)
    rng = np.random.default_rng(0)
    x, r = rng.normal(size=(3, 9)), rng.normal(size=(3, 9))
    ch = Channel(g, batch_size=3)
    ch.reset_rows(np.arange(3), x, r, [np.random.default_rng(i) for i in range(3)])
    obs = builder.build(x, r)
    again = ch.apply(builder.build(x, r), builder.slices, x, r, (g.neighbor_table >= 0)[None].astype(float))
    assert np.array_equal(obs, again)
    env = ConsensusGymEnv("constant", n_agents=5, obs_noise_std=0.0, delay_steps=0, quantisation_step=0.0)
    assert env._engine.conditions is None


def test_channel_validation() -> None:
    with pytest.raises(InvalidParameterError, match="delay_steps"):
        make_scenario("constant", delay_steps=1.5)
    with pytest.raises(InvalidParameterError, match="delay_steps"):
        make_scenario("constant", delay_steps=-1)
    with pytest.raises(InvalidParameterError, match="obs_noise_std"):
        make_scenario("constant", obs_noise_std=-0.1)
    with pytest.raises(InvalidParameterError, match="quantisation_step"):
        make_scenario("constant", quantisation_step=float("nan"))


def test_simulate_sees_the_observations_the_env_shows() -> None:
    """One code path: simulate with the adaptive controller equals an env loop with it (same seed,
    same instance, same link states and noise)."""
    sc = make_scenario("constant", n_agents=7, link_model="markov", link_mean_up=0.2, link_mean_down=0.1,
                       obs_noise_std=0.02, own_noise_std=0.01, delay_steps=2, quantisation_step=0.01)
    ctx = make_context(sc, dt=0.01)
    traj = simulate(sc, AdaptiveController(ctx, k=5.0), horizon=0.6, dt=0.01, seed=8)
    env = ConsensusGymEnv(sc, dt=0.01, max_cycles=60, obs_dtype=np.float64)
    ctl = AdaptiveController(env, k=5.0)
    ctl.reset()
    obs, _ = env.reset(seed=8)
    xs = [env.core.x[0].copy()]
    for _ in range(60):
        a, _ = ctl.predict(obs.reshape(7, -1))
        obs, *_ = env.step(a.reshape(-1))
        xs.append(env.core.x[0].copy())
    np.testing.assert_array_equal(np.stack(xs), traj.x)


# ---------------------------------------------------------------------------- extreme steps and noise
@pytest.mark.parametrize("q", [1e-320, 5e-324, 1e-300, 1e-20, 1e-9, 0.25, 1e5, 1e300, 1.7e308])
def test_quantisation_at_any_step_is_exact_or_the_identity(q: float) -> None:
    """``q * round(v / q)`` where that is representable (checked with Python's exact integer
    arithmetic on the floats' ratios), else ``v`` itself (``q`` below ``v``'s resolution):
    never the overflowed +-inf that turned neighbour values into +-bound."""
    from fractions import Fraction

    from consensus_env.channels import quantise

    v = np.array([0.0, -0.0, 0.3, -0.7, 1.234567, -2.5e-310, 1e10, -3e200, 1.5e308])
    got = quantise(v, q)
    assert np.all(np.isfinite(got))
    for vi, gi in zip(v.tolist(), got.tolist(), strict=True):
        ratio = Fraction(vi) / Fraction(q)
        if abs(ratio) >= 2**52:
            assert gi == vi  # below the float64 resolution of v: received unchanged
        else:
            k = round(ratio)  # Python rounds half to even, as numpy does
            assert gi == float(Fraction(q) * k)  # the nearest multiple of q, correctly rounded
            assert abs(Fraction(gi) - Fraction(vi)) <= Fraction(q) / 2 * (1 + 2**-40)


def test_subnormal_quantisation_step_keeps_neighbour_values() -> None:
    env = ConsensusGymEnv("constant", n_agents=6, quantisation_step=1e-320, obs_dtype=np.float64)
    obs, xs, _ = rollout(env, 5, seed=3)
    table, sl = env.scenario.graph.neighbor_table, env.obs_slices
    for o, x in zip(obs, xs, strict=True):
        assert np.array_equal(o[:, sl["x_nbr"]], x[table])  # not +-1e6


def test_overflowing_noise_saturates_at_the_observation_bound() -> None:
    env = ConsensusGymEnv("constant", n_agents=5, obs_noise_std=1e308, own_noise_std=1e308,
                          obs_dtype=np.float64)
    obs, *_ = rollout(env, 3, seed=1)
    bound = env._engine.state_bound
    for o in obs:
        assert np.all(np.isfinite(o))
        assert np.all(np.abs(o[:, env.obs_slices["x_nbr"]]) <= bound)


def test_channel_constructor_validates_its_parameters() -> None:
    g = make_graph("ring", 4)
    for key, bad in (("noise_std", -1.0), ("own_noise_std", float("nan")),
                     ("quantisation_step", float("inf")), ("noise_std", "0.1"), ("quantisation_step", True)):
        name = {"noise_std": "obs_noise_std"}.get(key, key)
        with pytest.raises(InvalidParameterError, match=rf"{name}: must be a finite number >= 0"):
            Channel(g, batch_size=1, **{key: bad})
    with pytest.raises(InvalidParameterError, match="delay_steps"):
        Channel(g, batch_size=1, delay_steps=-1)
    Channel(g, batch_size=1, noise_std=np.float32(0.1), delay_steps=np.int64(2))  # numpy numbers
