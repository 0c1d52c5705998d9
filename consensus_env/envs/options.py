"""The environments' options and argument checks, shared by every shell.

:data:`ENV_OPTIONS` are the options every environment takes beside its scenario overrides (any
keyword of :func:`~consensus_env.scenarios.make_scenario`); :class:`EnvOptions` holds them
validated. A new option is one entry in :data:`ENV_OPTIONS`, one field of :class:`EnvOptions` and
its check in :meth:`EnvOptions.from_kwargs`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from consensus_env.backends import BACKENDS
from consensus_env.checks import FLOAT_MAX, brief, check_choice, is_integer, real_value
from consensus_env.core import METHODS
from consensus_env.errors import InvalidParameterError, reject_unknown
from consensus_env.rewards import DEFAULT_CONTROL_COST, REWARDS
from consensus_env.scenarios import Scenario, make_scenario

#: Largest ``control_cost``: ``c a^2 <= c`` must fit the float32 rewards of the SB3 adapter.
MAX_CONTROL_COST = 1e30

#: Environment options (everything else in ``**options`` is a scenario override) and defaults.
ENV_OPTIONS: dict[str, Any] = {
    "prev_action": False,
    "time_feature": False,
    "graph_obs": False,
    "reward": "local",
    "control_cost": DEFAULT_CONTROL_COST,
    "obs_dtype": np.float32,
    "method": "auto",
    "substeps": "auto",
    "scale_free": False,
    "action_gain": 10.0,
    "max_degree": None,
    "backend": "auto",
    "device": None,
}

_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))

#: The options ``reset(options=...)`` accepts (none so far: an episode is set by its seed).
RESET_OPTIONS: tuple[str, ...] = ()


@dataclass(frozen=True)
class EnvOptions:
    """Validated environment options (see the env docstrings' *Arguments* table)."""

    prev_action: bool = False
    time_feature: bool = False
    graph_obs: bool = False
    reward: str = "local"
    control_cost: float = DEFAULT_CONTROL_COST
    obs_dtype: np.dtype[Any] = field(default_factory=lambda: np.dtype(np.float32))
    method: str = "auto"
    substeps: int | str = "auto"
    #: scale-free observations (:mod:`consensus_env.observations`) and actions
    #: ``u_i = min(action_gain * s_i, u_max) * a_i`` (``a_i`` in ``[-1, 1]``)
    scale_free: bool = False
    action_gain: float = 10.0
    #: neighbour slots of the observations (``None``: the graph's maximum degree); the slots beyond
    #: the graph's are padding (:class:`~consensus_env.observations.LocalObservation`)
    max_degree: int | None = None
    #: the core's backend (:data:`consensus_env.backends.BACKENDS`) and the torch backend's device
    backend: str = "auto"
    device: Any = None

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> EnvOptions:
        kw = {**ENV_OPTIONS, **kwargs}
        for name in ("prev_action", "time_feature", "graph_obs", "scale_free"):
            if not isinstance(kw[name], (bool, np.bool_)):
                raise InvalidParameterError(f"{name}: must be True or False, got {brief(kw[name])}")
        check_choice("reward", kw["reward"], REWARDS)
        c = kw["control_cost"]
        if not (math.isfinite(real_value(c)) and 0 <= c <= MAX_CONTROL_COST):
            raise InvalidParameterError(f"control_cost: must be a number in [0, {MAX_CONTROL_COST:g}] "
                                        f"(rewards must fit float32), got {brief(c)}")
        dtype = float_dtype(kw["obs_dtype"])
        if dtype is None:
            raise InvalidParameterError(f"obs_dtype: must be float32 or float64 (np.float32, np.float64 or "
                                        f"their names), got {brief(kw['obs_dtype'])}")
        check_choice("method", kw["method"], METHODS)
        s = kw["substeps"]
        auto = isinstance(s, str) and s == "auto"
        if not auto and not (is_integer(s) and s >= 1):
            raise InvalidParameterError(f"substeps: must be 'auto' or an int >= 1, got {brief(s)}")
        g = kw["action_gain"]
        if not (math.isfinite(real_value(g)) and g > 0):
            raise InvalidParameterError(f"action_gain: must be a finite number > 0, got {brief(g)}")
        d = kw["max_degree"]
        if d is not None and not (is_integer(d) and d >= 1):
            raise InvalidParameterError(f"max_degree: must be None or an int >= 1 (slots), got {brief(d)}")
        check_choice("backend", kw["backend"], BACKENDS)
        return cls(bool(kw["prev_action"]), bool(kw["time_feature"]), bool(kw["graph_obs"]), kw["reward"],
                   float(c), dtype, kw["method"], "auto" if auto else int(s),
                   scale_free=bool(kw["scale_free"]), action_gain=float(g),
                   max_degree=None if d is None else int(d), backend=kw["backend"], device=kw["device"])


def float_dtype(value: Any) -> np.dtype[Any] | None:
    """``np.dtype(value)`` if that is float32 or float64, else ``None`` (``None`` itself, which numpy
    reads as float64, and anything numpy cannot read as a dtype, included)."""
    if value is None:
        return None
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError):
        return None
    return dtype if dtype in _FLOAT_DTYPES else None


def resolve_scenario(scenario: Scenario | str, overrides: dict[str, Any]) -> Scenario:
    """A :class:`Scenario` from a registered name or an instance, with ``overrides`` applied."""
    if isinstance(scenario, Scenario):
        return scenario.replace(**overrides) if overrides else scenario
    if isinstance(scenario, str):
        return make_scenario(scenario, **overrides)
    raise InvalidParameterError(
        f"scenario: must be a registered name (see list_scenarios()) or a Scenario, got {brief(scenario)}"
    )


def check_max_cycles(value: Any, dt: float = 1.0) -> int:
    """``max_cycles`` as an int ``>= 1`` whose episode length ``max_cycles * dt`` is finite."""
    if not is_integer(value) or value < 1:
        raise InvalidParameterError(f"max_cycles: must be an int >= 1, got {brief(value)}")
    if not math.isfinite(real_value(value) * dt):
        raise InvalidParameterError(f"max_cycles, dt: the episode length max_cycles * dt = {brief(value)} * "
                                    f"{dt:g} s overflows; allowed: max_cycles * dt <= {FLOAT_MAX:g}")
    return int(value)


def check_render_mode(render_mode: Any, allowed: list[str]) -> str | None:
    if render_mode is not None and not (isinstance(render_mode, str) and render_mode in allowed):
        raise InvalidParameterError(f"render_mode: must be None or one of {allowed}, "
                                    f"got {brief(render_mode)}")
    return None if render_mode is None else str(render_mode)


def check_reset_options(options: Any, where: str, strict: bool = True) -> dict[str, Any]:
    """``options`` of a ``reset`` as a dict, or a typed error: ``None`` or a dict whose keys are
    :data:`RESET_OPTIONS`. An unknown key raises UnknownParameterError naming the allowed ones;
    with ``strict=False`` it is ignored (PettingZoo's API test passes ``options={"options": 1}``
    and requires ``reset`` to accept it without a warning)."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InvalidParameterError(f"options: must be None or a dict, got {type(options).__name__}")
    if strict:
        reject_unknown(options, RESET_OPTIONS, f"{where}.reset(options=...)")
    return {k: v for k, v in options.items() if k in RESET_OPTIONS}
