"""The frozen v1 tasks: their definitions, envs, seeds, the symmetry split and the baselines'
shipped tuned values."""

from __future__ import annotations

import dataclasses
import itertools

import gymnasium as gym
import numpy as np
import pytest
import scipy.linalg
from conftest import dense_plant
from scipy.integrate import solve_ivp

import consensus_env  # noqa: F401  (registers the ids)
from baselines.tuned import BENCHMARK_BASELINES, baseline_factory
from consensus_env.benchmark import (
    SUITES,
    SYMMETRY_CASES,
    get_task,
    list_tasks,
    run_episodes,
    tuned_parameters,
)
from consensus_env.benchmark.instances import TaskScenario
from consensus_env.envs.engine import BatchedConsensusEnv
from consensus_env.errors import InvalidParameterError
from consensus_env.links import alternating_schedule
from consensus_env.simulate import simulate

#: The v1 definitions, frozen: a change to a task (or to what builds it, e.g. a graph generator)
#: changes its hash; such a change must be a new version of the task, not an edit of v1.
FROZEN_V1 = {
    "Paper3-v1": "935a36f00cbf1237",
    "Ring10-v1": "fd622b96976cb1ed",
    "Ring10TV-v1": "af96b85a298c9775",
    "Ring10Sat-v1": "ceef1caff98fd52f",
    "SmallWorld20Links-v1": "63d4dace8c671bde",
    "SmallWorld20Noisy-v1": "4f237bc649d2b6a0",
    "SmallWorld100-v1": "44cbd1504d2c18f0",
}
FROZEN_V2 = {
    "Ring10Sat-v2": "e4d9b042fceebe9b",
    "SmallWorldScale-v2": "274e917343526d12",
}
FROZEN_GENERALISATION = {
    "SplitSize-v1": "fde7d8ded77afb33",
    "SplitFamily-v1": "9e5c85f6a65bea50",
    "SplitLinks-v1": "a91cb636c5a9dd38",
    "SplitCoefficients-v1": "a348c41b3e9d4401",
    "SplitTimeVariation-v1": "aac3c1a6e42c2844",
    "SplitInformation-v1": "3c06b70abc4b1951",
}


def test_the_v1_v2_and_generalisation_tasks_are_frozen() -> None:
    assert list_tasks() == [*FROZEN_V1, *FROZEN_V2, *FROZEN_GENERALISATION]
    assert SUITES["generalisation"] == tuple(FROZEN_GENERALISATION)
    assert not set(SUITES["generalisation"]) & (set(SUITES["v1"]) | set(SUITES["v2"]))
    for task_id, digest in {**FROZEN_V1, **FROZEN_V2, **FROZEN_GENERALISATION}.items():
        assert get_task(task_id).definition_hash() == digest, f"{task_id} changed: make it a new version"


#: (task, test case) pairs: the v1 tasks, Ring10Sat-v2 and every test case of the generalisation tasks.
INTEGRATOR_CASES = [*((t, None) for t in [*FROZEN_V1, "Ring10Sat-v2"]),
                    *((t, c.label) for t in FROZEN_GENERALISATION for c in get_task(t).test_cases)]


@pytest.mark.parametrize(("task_id", "case"), INTEGRATOR_CASES)
def test_each_task_runs_its_own_integrator_accurately(task_id: str, case: str | None) -> None:
    """Every env of a task (and of each test case of a generalisation task) steps with the task's
    method and substeps (reported in the infos), and a zero-input episode of one test instance
    matches an independent solution: expm of the plant matrix (constant coefficients) or solve_ivp
    (DOP853 at 1e-12) of the time-varying plant, to 1e-6 of the state's scale, up to the end or the
    last step within the divergence bound (link failures, drawn per step: only the integrator is
    checked)."""
    task = get_task(task_id)
    env = BatchedConsensusEnv(batch_size=1, **task.make_env_kwargs("controller", case=case))
    assert (env.core.method, env.core.substeps) == (task.method, task.substeps)
    assert task.method == "rk4" or task.substeps == 1
    env.seed_rows(range(1), [task.test_seeds[0]])
    env.reset_rows(np.arange(1))
    assert env.info(0)["substeps"] == task.substeps
    if env.scenario.link_model != "none":
        return
    sc = env.scenario
    x0, c = sc.sample(np.random.default_rng(task.test_seeds[0]))
    np.testing.assert_array_equal(env.x0[0], x0)
    x, horizon = x0, 0.0  # the state at the last step within the divergence bound (Ring10Sat diverges)
    for _ in range(task.max_cycles):
        env.step(np.zeros((1, env.n)))
        if env.core.diverged[0]:
            break
        x, horizon = env.core.x[0].copy(), float(env.core.t[0])
    assert horizon >= 0.25 * task.horizon  # (open-loop unstable cases diverge under zero input)
    g = sc.graph.to_networkx()
    if sc.time_varying:
        def rhs(t: float, x: np.ndarray) -> np.ndarray:
            sa = np.sum(c.weight * np.sin(c.omega * t + c.phase_alpha), axis=1)
            sb = np.sum(c.weight * np.sin(c.omega * t + c.phase_beta), axis=1)
            alpha, beta = c.alpha_bar * (1 + sc.amplitude * sa), c.beta_bar * (1 + sc.amplitude * sb)
            return dense_plant(g, alpha, beta) @ x

        truth = solve_ivp(rhs, (0.0, horizon), x0, method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
    else:
        truth = scipy.linalg.expm(dense_plant(g, c.alpha_bar, c.beta_bar) * horizon) @ x0
    scale = max(float(np.max(np.abs(x0))), float(np.max(np.abs(truth))))
    np.testing.assert_allclose(x, truth, rtol=0, atol=1e-6 * scale)


def test_the_tasks_span_the_conditions_the_issue_names() -> None:
    scenarios = {t: get_task(t).build_scenario() for t in dict.fromkeys([*SUITES["v1"], *SUITES["v2"]])}
    assert 6 <= len(scenarios) <= 10
    assert any(sc.link_model != "none" for sc in scenarios.values())
    assert any(sc.obs_noise_std > 0 and sc.delay_steps > 0 for sc in scenarios.values())
    assert any(sc.time_varying for sc in scenarios.values())
    assert any(sc.n_agents >= 100 for sc in scenarios.values())
    sat = scenarios["Ring10Sat-v1"]  # an open-loop unstable plant with a binding u_max
    assert sat.u_max <= 1.0 and sat.alpha_range[1] * 2 < sat.beta_range[0] * 2 + 0.75
    assert get_task("Paper3-v1").paper_theory and not get_task("Ring10Sat-v1").paper_theory


def test_seed_ranges_are_disjoint_and_lookup_is_forgiving() -> None:
    for task_id in list_tasks():
        t = get_task(task_id)
        spans = sorted([t.train_seeds, t.validation_seeds, t.test_seeds])
        assert all(a[1] <= b[0] for a, b in itertools.pairwise(spans))
        assert t.seeds("test", 3) == list(range(t.test_seeds[0], t.test_seeds[0] + 3))
    assert get_task("ring10-V1") is get_task("consensus_env/Ring10-v1")
    with pytest.raises(InvalidParameterError, match="known"):
        get_task("Ring10-v9")
    with pytest.raises(InvalidParameterError, match="interface"):
        get_task("Ring10-v1").make_env_kwargs("human")


@pytest.mark.parametrize("task_id", ["Ring10-v1", "SmallWorld20Links-v1"])
def test_gym_ids_build_the_task_env(task_id: str) -> None:
    task = get_task(task_id)
    env = gym.make(task.gym_id)
    obs, _ = env.reset(seed=task.test_seeds[0])
    assert obs.shape == env.observation_space.shape
    assert env.observation_space.contains(obs)
    inner = env.unwrapped
    assert isinstance(inner.scenario, TaskScenario) and inner.max_cycles == task.max_cycles
    total, done, steps = 0.0, False, 0
    while not done:
        obs, r, term, trunc, _ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        total, done, steps = total + r, term or trunc, steps + 1
    zero = run_episodes(task.make_env_kwargs(), None, [task.test_seeds[0]])
    assert steps == task.max_cycles
    assert total == pytest.approx(-task.max_cycles * zero.primary[0], rel=1e-9)
    vec = gym.make_vec(task.gym_id, num_envs=2, vectorization_mode="vector_entry_point")
    vobs, _ = vec.reset(seed=0)
    assert vobs.shape == (2, *obs.shape)


class LinearScaleFree:
    """A fixed linear policy on the scale-free observations: ``a = (-k e + g sum_j (x_j - x_i)) / kappa``
    (each term relative to the agent's scale), clipped."""

    def __init__(self, env: object, k: float = 5.0, g: float = 1.0) -> None:
        self.slices = env.observation_builder.slices  # type: ignore[attr-defined]
        self.k, self.g, self.kappa = k, g, env.options.action_gain  # type: ignore[attr-defined]

    def reset(self) -> None: ...

    def predict(self, obs: np.ndarray, state: object = None, episode_start: object = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        e = obs[:, self.slices["e"].start]
        nbr = obs[:, self.slices["x_nbr"]].sum(axis=1)
        return np.clip((-self.k * e + self.g * nbr) / self.kappa, -1, 1)[:, None], None


def test_symmetry_split() -> None:
    """The split's definition: |dJ| < log10 2 (mean J over the test seeds, a factor 2 of error).
    Negation and 10x scaling are exact symmetries of a linear policy on the scale-free interface
    (to round-off, seed by seed). A shift by one range width is not a symmetry of the plant (it
    does not preserve consensus states): that linear policy, which cannot compensate the plant,
    fails it (its offset error grows with the mean of x0), the scale-normalised adaptive law,
    which learns the plant, passes all three."""
    task = get_task("Ring10TV-v1")
    seeds = task.seeds("test", 16)
    j = {case: run_episodes(task.make_env_kwargs(symmetry=case), LinearScaleFree, seeds).primary
         for case in SYMMETRY_CASES}
    np.testing.assert_allclose(j["negated"], j["nominal"], atol=1e-9)
    np.testing.assert_allclose(j["scaled-10x"], j["nominal"], atol=1e-9)
    assert j["shifted"].mean() - j["nominal"].mean() > np.log10(2.0)
    tuned = baseline_factory("adaptive-tuned", task)
    jt = {case: run_episodes(task.make_env_kwargs("controller", symmetry=case), tuned, seeds).primary.mean()
          for case in SYMMETRY_CASES}
    for case in ("negated", "shifted", "scaled-10x"):
        assert abs(jt[case] - jt["nominal"]) < np.log10(2.0), case
    # the fixed transforms are paired with the random one: the same coefficients for every case
    sc = task.build_scenario("negated")
    base = task.build_scenario("nominal")
    x_neg, c_neg = sc.sample(np.random.default_rng(7))
    x_nom, c_nom = base.sample(np.random.default_rng(7))
    np.testing.assert_array_equal(x_neg, -x_nom)
    np.testing.assert_array_equal(c_neg.alpha_bar, c_nom.alpha_bar)
    np.testing.assert_array_equal(c_neg.phase_beta, c_nom.phase_beta)


def test_training_distribution_covers_the_symmetry_split() -> None:
    task = get_task("Ring10-v1")
    sc = task.build_scenario()
    rng = np.random.default_rng(0)
    x0 = np.stack([sc.sample(rng)[0] for _ in range(400)])
    assert (x0.mean(axis=1) < 0).mean() > 0.3 and (x0.mean(axis=1) > 0).mean() > 0.3  # both signs
    spread = x0.std(axis=1)
    assert spread.min() < 0.05 and spread.max() > 2.0  # scales from 0.1x to 10x


def test_shipped_tuned_values_load_and_beat_the_paper_settings_on_validation() -> None:
    for task_id in list_tasks():
        task = get_task(task_id)
        assert set(tuned_parameters(task_id, "adaptive-tuned")) == {"k", "gamma", "w_max_factor"}
        assert set(tuned_parameters(task_id, "fixed-gain-tuned")) == {"k"}
    task = get_task("Ring10-v1")
    seeds = task.seeds("validation", 8)
    kw = task.make_env_kwargs("controller")
    j = {name: run_episodes(kw, baseline_factory(name, task), seeds).primary.mean()
         for name in BENCHMARK_BASELINES}
    assert j["adaptive-tuned"] < j["adaptive"] < j["zero"]
    assert j["fixed-gain-tuned"] < j["fixed-gain"] < j["zero"]
    with pytest.raises(InvalidParameterError, match="consensus-tune"):
        tuned_parameters("Ring10-v7", "adaptive-tuned")


def test_ring10sat_v2_acts_with_the_actuators_range_and_every_classical_controller_stabilises_it() -> None:
    """Ring10Sat-v2's learner observes plain values and its action is ``u = u_max a`` (the same
    force for every instance: checked against the engine's applied input); the plant is open-loop
    unstable (zero input diverges on some test seeds), and no classical controller diverges on any
    of them (the v1 flaw drawn out)."""
    task = get_task("Ring10Sat-v2")
    kw = task.make_env_kwargs("learner")
    assert kw["scale_free"] is False and "action_gain" not in kw
    env = BatchedConsensusEnv(batch_size=2, **kw)
    env.seed_rows(range(2), task.seeds("test", 2))
    env.reset_rows(np.arange(2))
    a = np.array([[0.5] * env.n, [-0.25] * env.n])
    env.step(a)
    np.testing.assert_array_equal(env.applied_input(), env.u_max * a)
    seeds = task.seeds("test")
    ckw = task.make_env_kwargs("controller")
    assert run_episodes(ckw, None, seeds).diverged.sum() >= 4
    for name in ("fixed-gain", "fixed-gain-tuned", "adaptive", "adaptive-tuned", "oracle"):
        assert not run_episodes(ckw, baseline_factory(name, task), seeds).diverged.any(), name


def test_scale_transfer_task_builds_its_test_cases_on_one_observation_layout() -> None:
    """SmallWorldScale-v2: the test cases are the training family at n = 20, 1,000 and 10,000 (their
    own graphs), every one observed with the task's 8 neighbour slots (the same per-agent size), and
    the tuning space stays inside the sampled-data stable range."""
    task = get_task("SmallWorldScale-v2")
    assert [c.label for c in task.test_cases] == ["n20", "n1000", "n10000"]
    sizes = set()
    for case, n in (("n20", 20), ("n1000", 1000), ("n10000", 10_000)):
        sc = task.build_scenario(case=case)
        assert sc.n_agents == n and sc.graph.max_degree <= task.max_degree
        assert sc.x0_log10_scale == task.x0_log10_scale and sc.name == f"SmallWorldScale-v2/{case}"
        sizes.add(3 + 3 * task.max_degree + 2)
    assert task.build_scenario(case="n20").graph == task.build_scenario().graph
    env = BatchedConsensusEnv(batch_size=1, **task.make_env_kwargs("learner", case="n1000"))
    assert env.agent_observation_space.shape == (sizes.pop(),)
    assert task.tuning_k_max is not None and task.tuning_k_max < 2 / task.dt
    with pytest.raises(InvalidParameterError, match="test case"):
        task.make_env_kwargs(case="n5")


def test_generalisation_tasks_test_their_training_distribution_first_and_fit_one_layout() -> None:
    """Each generalisation task's first test case is its training distribution (the same instances
    from the same seeds); every case's graph fits the task's neighbour slots, so one policy reads
    every case through the same per-agent observation size."""
    for task_id in FROZEN_GENERALISATION:
        task = get_task(task_id)
        first = task.build_scenario(case=task.test_cases[0].label)
        assert dataclasses.replace(first, name=task.id) == task.build_scenario()
        x_case, c_case = first.sample(np.random.default_rng(task.test_seeds[0]))
        x_own, c_own = task.build_scenario().sample(np.random.default_rng(task.test_seeds[0]))
        np.testing.assert_array_equal(x_case, x_own)
        np.testing.assert_array_equal(c_case.beta_bar, c_own.beta_bar)
        sizes = set()
        for c in task.test_cases:
            sc = task.build_scenario(case=c.label)
            assert sc.name == f"{task.id}/{c.label}"
            assert sc.graph.max_degree <= (task.max_degree or task.build_scenario().graph.max_degree)
            env = BatchedConsensusEnv(batch_size=1, **task.make_env_kwargs("learner", case=c.label))
            sizes.add(env.agent_observation_space.shape)
        assert len(sizes) == 1, (task_id, sizes)


def test_schedule_cases_switch_through_round_robin_subgraphs_of_the_designed_graph() -> None:
    """SplitLinks-v1's schedule cases: group g holds the edges g, g + K, g + 2K, ... of the designed
    graph (written out here), their union is the graph, and a simulated episode shows exactly those
    up-fractions."""
    task = get_task("SplitLinks-v1")
    for label, groups in (("schedule-halves", 2), ("schedule-thirds", 3)):
        sc = task.build_scenario(case=label)
        edges = [tuple(int(v) for v in e) for e in sc.graph.edges.tolist()]
        expected = tuple(tuple(edges[k] for k in range(g, len(edges), groups)) for g in range(groups))
        assert sc.link_model == "schedule" and sc.link_schedule == expected
        assert {e for g in sc.link_schedule for e in g} == set(edges)
        traj = simulate(sc, None, horizon=1.0, dt=task.dt, seed=task.test_seeds[0])
        assert traj.links is not None
        fractions = {round(len(g) / len(edges), 9) for g in expected}
        assert set(np.round(traj.links["up_fraction"], 9)) == fractions
    with pytest.raises(InvalidParameterError, match="groups"):
        alternating_schedule(task.build_scenario().graph, 0)
