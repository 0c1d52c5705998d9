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
    "backend": "auto",
    "device": None,
}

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
    #: ``u_i = clip(action_gain * s_i * a_i, -u_max, u_max)``
    scale_free: bool = False
    action_gain: float = 10.0
    #: the core's backend (:data:`consensus_env.backends.BACKENDS`) and the torch backend's device
    backend: str = "auto"
    device: Any = None

    @classmethod
    def from_kwargs(cls, kwargs: dict[str, Any]) -> EnvOptions:
        kw = {**ENV_OPTIONS, **kwargs}
        for name in ("prev_action", "time_feature", "graph_obs", "scale_free"):
            if not isinstance(kw[name], (bool, np.bool_)):
                raise InvalidParameterError(f"{name}: must be True or False, got {kw[name]!r}")
        if kw["reward"] not in REWARDS:
            raise InvalidParameterError(f"reward: must be one of {list(REWARDS)}, got {kw['reward']!r}")
        c = kw["control_cost"]
        if isinstance(c, bool) or not isinstance(c, (int, float, np.integer, np.floating)) or not (
                math.isfinite(c) and 0 <= c <= MAX_CONTROL_COST):
            raise InvalidParameterError(f"control_cost: must be a number in [0, {MAX_CONTROL_COST:g}] "
                                        f"(rewards must fit float32), got {c!r}")
        try:
            dtype = np.dtype(kw["obs_dtype"])
        except TypeError:
            dtype = None
        if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise InvalidParameterError(f"obs_dtype: must be float32 or float64, got {kw['obs_dtype']!r}")
        if kw["method"] not in METHODS:
            raise InvalidParameterError(f"method: must be one of {list(METHODS)}, got {kw['method']!r}")
        s = kw["substeps"]
        if s != "auto" and (isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 1):
            raise InvalidParameterError(f"substeps: must be 'auto' or an int >= 1, got {s!r}")
        g = kw["action_gain"]
        if isinstance(g, bool) or not isinstance(g, (int, float, np.integer, np.floating)) or not (
                math.isfinite(g) and g > 0):
            raise InvalidParameterError(f"action_gain: must be a finite number > 0, got {g!r}")
        if not isinstance(kw["backend"], str) or kw["backend"] not in BACKENDS:
            raise InvalidParameterError(f"backend: must be one of {list(BACKENDS)}, got {kw['backend']!r}")
        return cls(bool(kw["prev_action"]), bool(kw["time_feature"]), bool(kw["graph_obs"]), kw["reward"],
                   float(c), dtype, kw["method"], s if s == "auto" else int(s),
                   scale_free=bool(kw["scale_free"]), action_gain=float(g), backend=kw["backend"],
                   device=kw["device"])


def resolve_scenario(scenario: Scenario | str, overrides: dict[str, Any]) -> Scenario:
    """A :class:`Scenario` from a registered name or an instance, with ``overrides`` applied."""
    if isinstance(scenario, Scenario):
        return scenario.replace(**overrides) if overrides else scenario
    if isinstance(scenario, str):
        return make_scenario(scenario, **overrides)
    raise InvalidParameterError(
        f"scenario: must be a registered name (see list_scenarios()) or a Scenario, got {scenario!r}"
    )


def check_max_cycles(value: Any, dt: float = 1.0) -> int:
    """``max_cycles`` as an int ``>= 1`` whose episode length ``max_cycles * dt`` is finite."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InvalidParameterError(f"max_cycles: must be an int >= 1, got {value!r}")
    if not math.isfinite(float(value) * dt):
        raise InvalidParameterError(f"max_cycles, dt: the episode length max_cycles * dt = {value} * {dt:g} "
                                    f"s overflows; allowed: max_cycles * dt <= {np.finfo(np.float64).max:g}")
    return int(value)


def check_render_mode(render_mode: Any, allowed: list[str]) -> str | None:
    if render_mode is not None and render_mode not in allowed:
        raise InvalidParameterError(f"render_mode: must be None or one of {allowed}, got {render_mode!r}")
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
