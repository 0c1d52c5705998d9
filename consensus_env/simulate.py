"""``simulate`` and ``simulate_batch``: run scenario instances under a policy, for control researchers.

One episode loop: :func:`record` drives an environments' engine
(:class:`~consensus_env.envs.batched.BatchedConsensusEnv`, one row per seed) under a policy and
records what it does; :func:`simulate_batch` builds the engine (float64 observations, or any
environment option) and calls it, :func:`simulate` is its ``B = 1`` case, and the benchmark's
:func:`consensus_env.benchmark.run_episodes` records its tasks' episodes with it. A trajectory is
therefore bit for bit what an environment seeded alike shows under the same actions.

Network conditions (a scenario's link model, noise, delay, quantisation;
:mod:`consensus_env.conditions`) act as in the envs: a :class:`Controller` receives the masked,
delayed, noisy observations. A callable ``policy(t, x, r)`` is centralised and gets the true
state (link failures still act on its plant).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from consensus_env import limits, metrics
from consensus_env.checks import brief, check_dt, check_seed
from consensus_env.envs.engine import BatchedConsensusEnv, real_array
from consensus_env.envs.options import resolve_scenario
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.links import CONNECTED_TOL
from consensus_env.observations import LocalObservation
from consensus_env.scenarios import Scenario

FloatArray = NDArray[np.float64]

METRIC_NAMES: tuple[str, ...] = ("final_error", "disagreement", "tracking_ise", "time_to_consensus",
                                 "control_effort", "diverged")


@runtime_checkable
class Controller(Protocol):
    """A policy acting on batched local observations (rows = agents), SB3 style."""

    def reset(self) -> None: ...

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[Any], Any]: ...


@dataclass(frozen=True)
class Trajectory:
    """A simulated run. ``t (K+1,)`` in seconds, ``x, r (K+1, n)``, ``u (K, n)`` the held inputs.

    ``diverged`` is True when the divergence guard stopped the run early; the arrays then end
    at the step where it tripped. ``estimates`` holds the controller's internal estimates
    (``controller.estimates()``) on the same grid when it has any, else ``None``: entry ``0``
    after ``reset``, entry ``k + 1`` after the ``predict`` of step ``k``. For the adaptive
    controller, ``"w_self" (K+1, n)`` and ``"w_edge" (K+1, E)`` (directed-edge order), where
    entry ``k + 1`` is the estimate the input held over ``[t_k, t_k+1)`` was computed with.

    ``links`` (scenarios with a link model, else ``None``): ``"up_fraction" (K+1,)`` the
    fraction of links up and ``"lambda2" (K+1,)`` the algebraic connectivity of the
    instantaneous graph, entry ``k`` for the state that held over ``[t_k, t_k+1)``.
    """

    t: FloatArray
    x: FloatArray
    r: FloatArray
    u: FloatArray
    diverged: bool
    dt: float
    scenario: Scenario = field(repr=False)
    estimates: dict[str, FloatArray] | None = field(default=None, repr=False)
    links: dict[str, FloatArray] | None = field(default=None, repr=False)

    def metrics(self, eps: float = 0.01) -> dict[str, float]:
        """The consensus metrics of :mod:`consensus_env.metrics` for this run; with a link
        model also ``link_connected_fraction`` and ``link_mean_lambda2`` over the steps run."""
        x0 = self.x[0]
        out: dict[str, float] = {
            "final_error": float(metrics.final_error(self.x[-1], x0)),
            "disagreement": float(metrics.disagreement(self.x[-1])),
            "tracking_ise": float(metrics.tracking_ise(self.x, self.r, self.t)),
            "time_to_consensus": float(metrics.time_to_consensus(self.x, self.t, x0, eps)),
            "control_effort": float(metrics.control_effort(self.u, self.dt)),
            "diverged": bool(self.diverged),
        }
        if self.links is not None:
            l2 = self.links["lambda2"][: max(len(self.t) - 1, 1)]
            out["link_connected_fraction"] = float(np.mean(l2 > CONNECTED_TOL))
            out["link_mean_lambda2"] = float(np.mean(l2))
        return out


@dataclass(frozen=True)
class BatchTrajectory:
    """``B`` simulated runs on one time grid. ``t (K+1,)``, ``x, r (K+1, B, n)``, ``u (K, B, n)``.

    ``diverged (B,)``; ``steps (B,)`` the number of steps each row ran before its divergence
    guard tripped (``K`` if it never did; a diverged row is frozen afterwards and its
    recorded ``u`` is 0). ``seeds`` the seed of each row. ``estimates`` name ->
    ``(K+1, len(estimate_rows), ...)`` for the recorded rows, or ``None``. ``links``: as
    :attr:`Trajectory.links`, arrays ``(K+1, B)``, or ``None``. ``returns (B,)``: each row's
    undiscounted return of the engine's reward (the agents' mean per step, the steps after the
    row's episode ended not counted). ``bound``: the engine's state bound (observations, rewards
    and the benchmark's scores read ``x`` clipped to it).
    """

    t: FloatArray
    x: FloatArray
    r: FloatArray
    u: FloatArray
    diverged: NDArray[np.bool_]
    steps: NDArray[np.int64]
    dt: float
    scenario: Scenario = field(repr=False)
    seeds: tuple[int | None, ...] = ()
    estimates: dict[str, FloatArray] | None = field(default=None, repr=False)
    estimate_rows: tuple[int, ...] = ()
    links: dict[str, FloatArray] | None = field(default=None, repr=False)
    returns: FloatArray | None = field(default=None, repr=False)
    bound: float = float("inf")

    @property
    def batch_size(self) -> int:
        return int(self.x.shape[1])

    def row(self, b: int) -> Trajectory:
        """Row ``b`` as a :class:`Trajectory` (cut at its divergence step, as ``simulate`` does)."""
        s = int(self.steps[b])
        est = None
        if self.estimates is not None and b in self.estimate_rows:
            j = self.estimate_rows.index(b)
            est = {k: v[: s + 1, j] for k, v in self.estimates.items()}
        links = None if self.links is None else {k: v[: s + 1, b] for k, v in self.links.items()}
        return Trajectory(t=self.t[: s + 1], x=self.x[: s + 1, b], r=self.r[: s + 1, b],
                          u=self.u[:s, b], diverged=bool(self.diverged[b]), dt=self.dt,
                          scenario=self.scenario, estimates=est, links=links)

    def metrics(self, eps: float = 0.01) -> dict[str, NDArray[Any]]:
        """Per-row metrics ``(B,)``, identical to ``row(b).metrics(eps)`` (vectorised over the
        rows that never diverged)."""
        x0 = self.x[0]
        out: dict[str, NDArray[Any]] = {
            "final_error": np.asarray(metrics.final_error(self.x[-1], x0), dtype=np.float64),
            "disagreement": np.asarray(metrics.disagreement(self.x[-1]), dtype=np.float64),
            "tracking_ise": np.asarray(metrics.tracking_ise(self.x, self.r, self.t), dtype=np.float64),
            "time_to_consensus": np.asarray(metrics.time_to_consensus(self.x, self.t, x0, eps),
                                            dtype=np.float64),
            "control_effort": np.asarray(metrics.control_effort(self.u, self.dt), dtype=np.float64),
            "diverged": self.diverged.copy(),
        }
        if self.links is not None:
            l2 = self.links["lambda2"][:-1]  # (K, B): the states the steps ran with
            out["link_connected_fraction"] = np.mean(l2 > CONNECTED_TOL, axis=0)
            out["link_mean_lambda2"] = np.mean(l2, axis=0)
        for b in np.flatnonzero(self.diverged):
            for name, value in self.row(int(b)).metrics(eps).items():
                out[name][b] = value
        return out


def num_steps(horizon: float, dt: float) -> int:
    """``K = horizon / dt``, which must be a whole number (to 1e-9 relative) and finite."""
    dt = check_dt(dt)
    horizon = check_dt(horizon, "horizon")
    ratio = horizon / dt
    if not math.isfinite(ratio):
        raise InvalidParameterError(f"horizon, dt: horizon / dt = {horizon:g} / {dt:g} overflows; the "
                                    f"number of steps must be finite")
    k = round(ratio)
    if k < 1 or abs(k * dt - horizon) > 1e-9 * max(1.0, horizon):
        raise InvalidParameterError(
            f"horizon: must be a whole multiple of dt={dt}; got horizon={horizon} "
            f"({horizon / dt:.6g} steps). Use horizon={max(k, 1) * dt:g}."
        )
    return int(k)


def simulate(scenario: Scenario | str, policy: Any = None, *, horizon: float, dt: float,
             seed: int | None = None, method: str = "auto", record_estimates: bool = True) -> Trajectory:
    """Simulate one instance of ``scenario`` for ``horizon`` seconds in steps of ``dt``.

    Args:
        scenario: a :class:`Scenario` or a registered name.
        policy: ``None`` (zero input), a callable ``policy(t, x, r) -> u`` on physical
            values (``x, r, u`` of shape ``(n,)``, ``u`` clipped to ``+-u_max``), or a
            :class:`Controller` acting on local observations ``(n, obs_dim)`` with actions in
            ``[-1, 1]`` scaled by ``u_max`` (see :func:`simulate_batch`).
        horizon: seconds; a whole multiple of ``dt``.
        dt: step length in seconds.
        seed: seed of the instance's random draws (coefficients, ``x0``).
        method: the core's integration method.
        record_estimates: record the controller's ``estimates()`` (if it has them) in
            :attr:`Trajectory.estimates`.
    """
    batch = simulate_batch(scenario, policy, horizon=horizon, dt=dt, seeds=[seed], method=method,
                           estimate_rows=(0,) if record_estimates else None)
    return batch.row(0)


def simulate_batch(scenario: Scenario | str, policy: Any = None, *, horizon: float, dt: float,
                   seeds: Sequence[int | None], method: str = "auto",
                   estimate_rows: Sequence[int] | None = None,
                   progress: Callable[[int], None] | None = None) -> BatchTrajectory:
    """Simulate ``B = len(seeds)`` instances of ``scenario`` at once, row ``b`` drawn from
    ``np.random.default_rng(seeds[b])`` (the same instance as ``simulate(..., seed=seeds[b])``, and
    as an environment after ``reset(seed=seeds[b])``; ``None``: fresh entropy).

    The run is ``K = horizon / dt`` steps of the environments' engine
    (:class:`~consensus_env.envs.batched.BatchedConsensusEnv`: the same core, clipping, network
    conditions and observations as every environment), with ``x, r`` recorded from its core
    (the true state) after each step. Observations are what the environments show: built from the
    state clipped to ``+-min(divergence_bound, 1e15)`` (the same values until a row diverges).

    A :class:`Controller` gets observations ``(B * n, obs_dim)`` (row ``b * n + i`` = agent ``i``
    of instance ``b``), float64, in the layout of its own ``observation_builder`` if it has one
    (the optional ``prev_u`` / ``time`` features included), else the default layout. Before the
    run it is given the engine's core with ``attach(core)`` if it has that method (privileged
    controllers read the true coefficients from it; stateful ones size their state to ``B``),
    then ``reset()``; ``predict`` is called once per step with ``episode_start`` True on the
    first step; after the run it is given ``detach()`` if it has that method. Its actions
    ``(B * n, 1)`` are clipped to ``[-1, 1]`` and applied as ``u = u_max a``. A callable
    ``policy(t, x, r) -> u (n,)`` is called per row on the true state; ``u`` is clipped to
    ``+-u_max`` and applied through the same action scaling (``a = u / u_max``). A diverged row is
    frozen and its recorded ``u`` is 0.

    Args:
        estimate_rows: rows whose controller ``estimates()`` to record (``None``: none).
        progress: called with ``1`` after every step (progress bars).

    Raises:
        InvalidParameterError: a bad scenario, ``horizon``, ``dt``, seed or policy.
        InvalidActionError: a policy returned actions of the wrong shape, type, or not finite.
    """
    sc = resolve_scenario(scenario, {})
    k = num_steps(horizon, dt)
    b = _count(seeds)  # (the size first: a range of 10^10 seeds is refused before it is walked)
    limits.check_trajectory(k, b, sc.n_agents, param="horizon, dt, seeds")  # before allocating
    seed_list = check_seeds(seeds)
    b = len(seed_list)
    controller = _is_controller(policy)
    features: dict[str, bool] = {}
    own = getattr(policy, "observation_builder", None) if controller else None
    if isinstance(own, LocalObservation):
        if own.graph != sc.graph:
            raise InvalidParameterError(
                f"policy: built for graph {own.graph!r}, but scenario {sc.name!r} has {sc.graph!r}"
            )
        features = {"prev_action": own.prev_action, "time_feature": own.time_feature}
    eng = BatchedConsensusEnv(sc, batch_size=b, dt=dt, max_cycles=k, method=method, obs_dtype=np.float64,
                              where="simulate", **features)
    eng.seed_rows(range(b), seed_list)
    eng.reset_rows(np.arange(b))
    return record(eng, policy, seeds=seed_list, estimate_rows=estimate_rows, progress=progress)


def record(engine: BatchedConsensusEnv, policy: Any = None, *, seeds: Sequence[int | None] = (),
           estimate_rows: Sequence[int] | None = None, progress: Callable[[int], None] | None = None
           ) -> BatchTrajectory:
    """One episode of every row of ``engine`` (just reset; ``max_cycles`` steps) under ``policy``
    (``None``, a callable ``policy(t, x, r) -> u`` or a :class:`Controller`, as in
    :func:`simulate_batch`), recorded. The controller acts on the engine's own observations and
    actions (its options: plain or scale-free, padded slots); ``u`` is the physical input the
    engine applied. ``seeds`` only labels the rows of the result."""
    controller = _is_controller(policy)
    labels: list[int | None] = list(seeds) if seeds else [None] * engine.batch_size
    try:
        if controller:
            if hasattr(policy, "attach"):
                policy.attach(engine.core)
            policy.reset()
        return _run(engine, policy if controller else None, None if controller else policy, labels,
                    estimate_rows, progress)
    finally:
        if controller and hasattr(policy, "detach"):
            policy.detach()


def _is_controller(policy: Any) -> bool:
    """Whether ``policy`` is a :class:`Controller` (else ``None`` or a callable), or InvalidParameterError."""
    controller = policy is not None and isinstance(policy, Controller)
    if policy is not None and not controller and not callable(policy):
        raise InvalidParameterError(
            f"policy: must be None, a callable policy(t, x, r) -> u, or a controller with "
            f"reset() and predict(); got {type(policy).__name__}"
        )
    return controller


def _count(seeds: Any) -> int:
    """How many seeds ``seeds`` holds, without walking it (a range beyond ``len()``'s reach counted
    exactly); InvalidParameterError unless it is a sequence of seeds."""
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, (Sequence, range, np.ndarray)):
        raise InvalidParameterError(f"seeds: must be a sequence of seeds (None or ints >= 0), one per row, "
                                    f"got {brief(seeds)}")
    if isinstance(seeds, range):
        span = seeds.stop - seeds.start
        return max(0, (span + seeds.step - (1 if seeds.step > 0 else -1)) // seeds.step)
    return len(seeds)


def check_seeds(seeds: Any) -> list[int | None]:
    """``seeds`` as a list of ``None`` or ints ``>= 0`` (:func:`~consensus_env.checks.check_seed`,
    at least one), or InvalidParameterError."""
    _count(seeds)
    out = [check_seed(s) for s in seeds]
    if not out:
        raise InvalidParameterError("seeds: need at least one seed")
    return out


def _run(eng: BatchedConsensusEnv, controller: Any, fn: Any, seeds: list[int | None],
         estimate_rows: Sequence[int] | None, progress: Callable[[int], None] | None) -> BatchTrajectory:
    """The loop of :func:`record`: one engine step per control step, recorded."""
    core, sc = eng.core, eng.scenario
    b, n, k, dt, u_max = eng.batch_size, eng.n, eng.max_cycles, eng.dt, eng.u_max
    rec_rows = tuple(int(i) for i in estimate_rows) if estimate_rows is not None else ()
    if rec_rows and (min(rec_rows) < 0 or max(rec_rows) >= b):
        raise InvalidParameterError(f"estimate_rows: must be row indices in 0..{b - 1}, got {rec_rows}")
    est_fn = getattr(controller, "estimates", None) if (controller is not None and rec_rows) else None
    est_hist: dict[str, list[FloatArray]] | None = None
    if callable(est_fn):
        first = est_fn()
        if first and all(np.shape(v)[:1] == (b,) for v in first.values()):
            est_hist = {name: [np.asarray(v)[list(rec_rows)].copy()] for name, v in first.items()}
    xs = np.zeros((k + 1, b, n))
    rs = np.zeros((k + 1, b, n))
    us = np.zeros((k, b, n))
    xs[0], rs[0] = core.x, core.r
    steps = np.full(b, k, dtype=np.int64)
    returns = np.zeros(b)
    cond = eng.conditions
    links = None if cond is None or cond.links is None else {
        "up_fraction": np.zeros((k + 1, b)), "lambda2": np.zeros((k + 1, b))}

    def record_links(i: int) -> None:
        if links is not None and cond is not None and cond.links is not None:
            links["up_fraction"][i] = cond.links.up.mean(axis=1)
            links["lambda2"][i] = cond.links.lambda2

    record_links(0)
    obs = eng.observe()
    state: Any = None
    zero = np.zeros((b, n))
    for step in range(k):
        if controller is not None:
            start = np.full(b * n, step == 0)
            action, state = controller.predict(obs.reshape(b * n, -1), state=state, episode_start=start,
                                               deterministic=True)
            a = _controller_actions(action, b, n)
        elif fn is not None:
            a = np.stack([_callable_input(fn, float(core.t[i]), core.x[i].copy(), core.r[i].copy(), n, u_max)
                          for i in range(b)]) / u_max
        else:
            a = zero
        was = core.diverged.copy()
        obs, rewards = eng.step_observe(a)[:2]
        returns += np.where(was, 0.0, np.add.reduce(rewards, axis=1) / n)
        us[step] = np.where(was[:, None], 0.0, eng.applied_input())
        steps[core.diverged & ~was] = step + 1
        record_links(step + 1)
        xs[step + 1], rs[step + 1] = core.x, core.r
        if est_hist is not None and callable(est_fn):
            for name, v in est_fn().items():
                est_hist[name].append(np.asarray(v)[list(rec_rows)].copy())
        if progress is not None:
            progress(1)
        if core.diverged.all():
            # every row frozen: fill the rest of the grid with the frozen states
            xs[step + 2:], rs[step + 2:] = core.x, core.r
            if links is not None:
                for arr in links.values():
                    arr[step + 2:] = arr[step + 1]
            if est_hist is not None:
                for hist in est_hist.values():
                    hist.extend([hist[-1]] * (k - step - 1))
            if progress is not None:
                progress(k - step - 1)
            break
    t: FloatArray = np.arange(k + 1, dtype=np.float64) * float(dt)
    estimates = {name: np.stack(h) for name, h in est_hist.items()} if est_hist is not None else None
    return BatchTrajectory(t=t, x=xs, r=rs, u=us, diverged=core.diverged.copy(), steps=steps,
                           dt=float(dt), scenario=sc, seeds=tuple(seeds), estimates=estimates,
                           estimate_rows=rec_rows, links=links, returns=returns, bound=eng.state_bound)


def _controller_actions(action: Any, b: int, n: int) -> NDArray[np.float64]:
    """A controller's ``predict`` output as validated ``(B, n)`` float64 actions."""
    arr = real_array(action, "policy: predict's actions").astype(np.float64, copy=False)
    if arr.size != b * n:
        raise InvalidActionError(f"policy: predict returned {arr.shape} actions, expected ({b * n}, 1)")
    if not np.all(np.isfinite(arr)):
        raise InvalidActionError("policy: predict returned NaN or inf actions")
    return arr.reshape(b, n)


def _callable_input(fn: Any, t: float, x: FloatArray, r: FloatArray, n: int, u_max: float) -> FloatArray:
    """``clip(fn(t, x, r), -u_max, u_max)`` as ``(n,)`` float64, validated."""
    u = real_array(fn(t, x, r), "policy: its inputs").astype(np.float64, copy=False)
    if u.size != n:
        raise InvalidActionError(f"policy: returned inputs of shape {u.shape}, expected ({n},), one per "
                                 "agent")
    if not np.all(np.isfinite(u)):
        raise InvalidActionError("policy: returned NaN or inf inputs")
    return np.clip(u.reshape(n), -u_max, u_max)
