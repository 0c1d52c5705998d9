"""The benchmark's classical baselines by name, for a task (:mod:`consensus_env.benchmark`).

=====================  ===========================================================================
name                   controller
=====================  ===========================================================================
``zero``               ``u = 0``
``fixed-gain``         ``u_i = -5 (x_i - r_i)``
``fixed-gain-tuned``   ``u_i = -k (x_i - r_i)``, ``k`` tuned per task (``consensus-tune``)
``adaptive``           the paper's settings: ``k = 5`` (Remark 5's ``(5, 5, 0)`` on 3 agents), ``gamma = 5``
``adaptive-tuned``     the adaptive law in each agent's units (:class:`~baselines.scaled.ScaleNormalised`),
                       ``k``, ``gamma`` and the projection bound tuned per task
``oracle``             PRIVILEGED: the true coefficients (a reference, not a baseline)
=====================  ===========================================================================

Every factory takes the env the controller acts in (the task's ``"controller"`` interface:
plain float64 observations, ``u = u_max a``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from baselines.adaptive import PAPER_GAMMA, PAPER_K, AdaptiveController, default_w_max
from baselines.oracle import OracleController
from baselines.scaled import ScaleNormalised
from baselines.simple import FixedGainController
from consensus_env.benchmark import Task, tuned_parameters
from consensus_env.errors import InvalidParameterError

__all__ = ["BENCHMARK_BASELINES", "baseline_factory"]

BENCHMARK_BASELINES: tuple[str, ...] = (
    "zero", "fixed-gain", "fixed-gain-tuned", "adaptive", "adaptive-tuned", "oracle")
DEFAULT_GAIN = 5.0

Factory = Callable[[Any], Any] | None


def baseline_factory(name: str, task: Task, params: Mapping[str, Any] | None = None) -> Factory:
    """``env -> controller`` for baseline ``name`` on ``task`` (``None`` for ``zero``: no input).

    ``params`` replaces the shipped tuned values of the ``*-tuned`` baselines (``consensus-tune``
    passes its trials): ``{"k"}`` for ``fixed-gain-tuned``; ``{"k", "gamma", "w_max_factor"}``
    for ``adaptive-tuned`` (the projection bound is ``w_max_factor`` times
    :func:`~baselines.adaptive.default_w_max`).
    """
    if name not in BENCHMARK_BASELINES:
        known = ", ".join(BENCHMARK_BASELINES)
        raise InvalidParameterError(f"policy: unknown baseline {name!r}; known: {known}")
    if name == "zero":
        return None
    if name == "fixed-gain":
        return lambda env: FixedGainController(env, k=DEFAULT_GAIN)
    if name == "oracle":
        return lambda env: OracleController(env)
    if name == "adaptive":
        def paper(env: Any) -> AdaptiveController:
            k = PAPER_K if env.scenario.n_agents == len(PAPER_K) else DEFAULT_GAIN
            return AdaptiveController(env, k=k, gamma=PAPER_GAMMA)
        return paper
    p = dict(params) if params is not None else tuned_parameters(task.id, name)
    if name == "fixed-gain-tuned":
        k = float(p["k"])
        return lambda env: FixedGainController(env, k=k)
    k, gamma, factor = float(p["k"]), float(p["gamma"]), float(p.get("w_max_factor", 1.0))

    def tuned(env: Any) -> ScaleNormalised:
        w_max = factor * default_w_max(env.scenario)
        return ScaleNormalised(env, lambda ctx: AdaptiveController(ctx, k=k, gamma=gamma, w_max=w_max))
    return tuned
