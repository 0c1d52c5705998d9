"""The one policy registry: every command's ``--policy`` names and ``PREFIX:PATH`` loaders.

A policy spec is a name or ``PREFIX:PATH``; :func:`resolve` turns it into a :class:`PolicyEntry`:
``factory(env) -> controller`` (``None`` for zero input: no controller at all) and the interface the
controller acts on (``"controller"``: plain float64 observations, ``u = u_max a``; ``"learner"``:
the task's own observations and actions). ``consensus-eval`` (scenario and task modes),
``consensus-benchmark``, ``consensus-tune`` and the learning curves all resolve through it.

=====================  ===================================================================
name                   controller
=====================  ===================================================================
``zero``               ``u = 0``
``fixed-gain``         ``u_i = -k (x_i - r_i)``, ``k`` = ``--k`` or :func:`paper_gains`
``consensus``          the consensus protocol ``u_i = -sum_j (x_i - x_j)``
``adaptive``           the paper's controller, ``k`` = ``--k`` or :func:`paper_gains`, ``gamma``
                       = ``--gamma`` (5)
``oracle``             PRIVILEGED: the true coefficients (a reference, not a baseline)
``fixed-gain-tuned``   a benchmark task's tuned fixed gain (:mod:`baselines.tuned`; needs ``--task``)
``adaptive-tuned``     a benchmark task's tuned adaptive law, in each agent's units (needs ``--task``)
=====================  ===================================================================

Learned policies: ``policy:PATH`` (the safe format, :mod:`consensus_env.policies`: a folder with
``policy.json`` and ``weights.npz``, or a run folder holding one in ``policy/``). ``sb3:PATH``,
``benchmarl:PATH`` and ``rllib:PATH`` name the same thing for a run of that framework: the safe
policy its run folder holds. Loading reads JSON and ``.npz`` arrays only and never runs code; a
framework checkpoint (an SB3 ``model.zip``, a BenchMARL or RLlib checkpoint) is not loaded: convert
it with ``consensus-export FRAMEWORK PATH`` (trusted files only, it unpickles) first. A policy is
bound to the env it acts in (:meth:`~consensus_env.policies.SavedPolicy.bind`), which refuses
another observation layout, action mapping or task (its definition hash) in one line. A residual
policy (interface ``"residual"``) acts on top of its base controller
(:class:`~consensus_env.wrappers.residual.ResidualPolicy`) on the controller interface. A policy trained on
a benchmark task is scored on that task only (``--task``): on another scenario it would act on another
problem, so the registry refuses it there (the library's :meth:`SavedPolicy.bind` still binds it to any env
whose observations and actions match, for a user who means to).

Policies of your own (a controller class, a model in memory): a :class:`PolicyEntry` (its
``factory(env)`` and interface; :func:`saved_entry` for a :class:`~consensus_env.policies.SavedPolicy`)
passed as ``policies={spec: entry}`` to :func:`training.evaluation.evaluate.evaluate` (scenarios) or
:func:`training.evaluation.tasks.evaluate_task` (a benchmark task) runs through the same path as
every named one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from baselines import (
    PAPER_K,
    AdaptiveController,
    ConsensusProtocolController,
    FixedGainController,
    OracleController,
)
from baselines.adaptive import PAPER_GAMMA
from baselines.tuned import baseline_factory
from consensus_env.benchmark import Task
from consensus_env.errors import InvalidParameterError
from consensus_env.policies.store import PREFIXES, load_saved, resolve_policy
from consensus_env.scenarios import Scenario
from consensus_env.wrappers.residual import ResidualInterface, ResidualPolicy

Factory = Callable[[Any], Any]
INTERFACES = ("controller", "learner")
#: Names of the classical policies (module docstring).
NAMES: tuple[str, ...] = ("zero", "fixed-gain", "consensus", "adaptive", "oracle", "fixed-gain-tuned",
                          "adaptive-tuned")
#: The names that read a task's tuned parameters.
TUNED: tuple[str, ...] = ("fixed-gain-tuned", "adaptive-tuned")
DEFAULT_GAIN = 5.0


@dataclass(frozen=True)
class PolicyEntry:
    """A resolved policy spec: ``factory(env)`` builds its controller (``None``: zero input) for an
    env of ``interface``; ``saved`` is the loaded policy of a ``PREFIX:PATH`` spec."""

    spec: str
    factory: Factory | None
    interface: str
    saved: Any = None


def paper_gains(scenario: Scenario) -> Any:
    """The gain ``k`` of ``fixed-gain`` and ``adaptive`` without ``--k``: the paper's Remark 5
    ``(5, 5, 0)`` on its 3-agent line, else 5 for every agent."""
    g = scenario.graph
    line = g.n == 3 and np.array_equal(g.edges, [[0, 1], [1, 2]])
    return PAPER_K if line else DEFAULT_GAIN


def known() -> str:
    """The accepted specs, for error messages and ``--help``."""
    return ", ".join([*NAMES, *(f"{p}:PATH" for p in PREFIXES)])


def resolve(spec: str, *, task: Task | None = None, k: Any = None, gamma: float | None = None) -> PolicyEntry:
    """The :class:`PolicyEntry` of ``spec`` (module docstring).

    ``task``: the benchmark task the policy acts on (needed by the ``*-tuned`` names; a learned
    policy is bound only to that task's envs). ``k``, ``gamma``: ``fixed-gain`` / ``adaptive``
    gains (``None``: :func:`paper_gains`, ``gamma`` 5).

    Raises:
        InvalidParameterError: an unknown name or prefix, a tuned name without a task, or a policy
            file that is missing, unsafe or unreadable (one line naming the file).
    """
    if not isinstance(spec, str):
        raise InvalidParameterError(f"policy: must be a name or PREFIX:PATH string, got {spec!r}")
    if spec in NAMES:
        return PolicyEntry(spec, _named(spec, task, k, gamma), "controller")
    prefix, sep, _ = spec.partition(":")
    if sep and prefix in PREFIXES:
        return saved_entry(spec, load_saved(spec), task)  # (an empty path is refused there, one line)
    raise InvalidParameterError(f"policy: unknown {spec!r}; known: {known()}")


def saved_entry(spec: str, saved: Any, task: Task | None = None) -> PolicyEntry:
    """The :class:`PolicyEntry` of a loaded (or in-memory) :class:`~consensus_env.policies.SavedPolicy`
    named ``spec``, bound to ``task``'s envs (:func:`bind_factory`)."""
    factory, interface = bind_factory(saved, task)
    return PolicyEntry(spec, factory, interface, saved)


def check(spec: str) -> None:
    """Refuse an unknown name or prefix without loading anything."""
    if spec in NAMES:
        return
    prefix, sep, path = spec.partition(":") if isinstance(spec, str) else ("", "", "")
    if not (sep and prefix in PREFIXES):
        raise InvalidParameterError(f"policy: unknown {spec!r}; known: {known()}")
    if not path:
        resolve_policy(spec)  # (refuses it: needs a path)


def _named(name: str, task: Task | None, k: Any, gamma: float | None) -> Factory | None:
    if name in TUNED:
        if task is None:
            raise InvalidParameterError(f"policy: {name} reads a benchmark task's tuned values; give --task")
        return baseline_factory(name, task)
    if name == "zero":
        return None
    if name == "consensus":
        return lambda env: ConsensusProtocolController(env)
    if name == "oracle":
        return lambda env: OracleController(env)
    g = PAPER_GAMMA if gamma is None else gamma

    def gains(env: Any) -> Any:
        return paper_gains(env.scenario) if k is None else k

    if name == "fixed-gain":
        return lambda env: FixedGainController(env, k=gains(env))
    return lambda env: AdaptiveController(env, k=gains(env), gamma=g)


def bind_factory(saved: Any, task: Task | None) -> tuple[Factory, str]:
    """``(factory, interface)`` of a loaded policy: ``factory(env)`` runs it in an env of ``task``'s
    ``interface``: bound to the learner interface's env (:meth:`SavedPolicy.bind`), or, for a residual
    policy, bound to the :class:`~consensus_env.wrappers.residual.ResidualInterface` over the
    controller interface's env and composed with its base controller
    (:class:`~consensus_env.wrappers.residual.ResidualPolicy`); the binding checked against ``task``."""
    spec = saved.spec
    if task is None and spec.task is not None:
        raise InvalidParameterError(f"policy: trained on task {spec.task} (definition hash "
                                    f"{spec.definition_hash}); score it on that task (--task {spec.task}): "
                                    f"on another scenario it acts on another problem")
    if spec.interface == "learner":
        return (lambda env: saved.bind(env, task=task)), "learner"
    if spec.interface != "residual" or not isinstance(spec.residual, Mapping):
        raise InvalidParameterError(f"policy: interface must be 'learner' or 'residual', "
                                    f"got {spec.interface!r}")
    if task is None:
        raise InvalidParameterError("policy: a residual policy acts on a benchmark task's base controller; "
                                    "give --task")
    name = str(spec.residual["base"])
    base = baseline_factory(name, task)
    if base is None:
        raise InvalidParameterError(f"policy: residual base {name!r} is no controller")
    bound, obs = float(spec.residual["bound"]), spec.observation

    def residual(env: Any) -> Any:
        iface = ResidualInterface(env, base(env), bound=bound, action_gain=obs.action_gain,
                                  prev_action=obs.prev_action, time_feature=obs.time_feature, base_name=name)
        return ResidualPolicy(iface, saved.bind(iface, task=task))
    return residual, "controller"
