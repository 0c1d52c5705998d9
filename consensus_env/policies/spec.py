"""The JSON spec of a saved policy: its network, the observation it reads, what it was trained on.

:class:`PolicySpec` (with :class:`NetworkSpec` and :class:`ObservationSpec`) is ``policy.json``
(:mod:`consensus_env.policies`). Every field is validated when a spec is built, from Python or
from JSON (:meth:`PolicySpec.from_json`): a bad value raises :class:`InvalidParameterError` naming
the field and the allowed values; an unknown field is refused, a missing one takes its default
only where the format gives one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any

from consensus_env.errors import InvalidParameterError

#: ``policy.json``'s ``"format"``.
FORMAT = "consensus_env-policy/1"
CELLS: tuple[str | None, ...] = (None, "gru", "lstm")
ACTIVATIONS = ("tanh", "relu")
SQUASHES = ("clip", "tanh")
INTERFACES = ("learner", "residual")
FRAMEWORKS = ("native", "sb3", "benchmarl", "rllib")


def _fail(where: str, message: str) -> InvalidParameterError:
    return InvalidParameterError(f"{where}: {message}")


def _int(where: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise _fail(where, f"must be an int >= {low}, got {value!r}")
    return int(value)


def _bool(where: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _fail(where, f"must be true or false, got {value!r}")
    return value


def _number(where: str, value: Any, low: float, *, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or (
            value <= low if strict else value < low):
        raise _fail(where, f"must be a finite number {'>' if strict else '>='} {low:g}, got {value!r}")
    return float(value)


def _choice(where: str, value: Any, allowed: tuple[Any, ...]) -> Any:
    if value not in allowed or isinstance(value, bool):
        raise _fail(where, f"must be one of {list(allowed)}, got {value!r}")
    return value


def _widths(where: str, value: Any) -> tuple[int, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, (tuple, list)):
        raise _fail(where, f"must be a list of layer widths (ints >= 1), got {value!r}")
    return tuple(_int(f"{where}[{k}]", v, 1) for k, v in enumerate(value))


def _plain_json(where: str, value: Any) -> Any:
    """``value`` if it is plain JSON (dicts with string keys, lists, strings, finite numbers, bools,
    null), else InvalidParameterError."""
    try:
        json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise _fail(where, f"must be plain JSON values ({exc})") from None
    return json.loads(json.dumps(value))


def _optional_dict(where: str, value: Any) -> dict[str, Any] | None:
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise _fail(where, f"must be an object or null, got {type(value).__name__}")
    out: dict[str, Any] = _plain_json(where, dict(value))
    return out


def _check_keys(where: str, data: Mapping[str, Any], cls: type) -> None:
    allowed = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise _fail(where, f"unknown field(s) {unknown}; allowed: {sorted(allowed)}")


def _required(where: str, data: Mapping[str, Any], cls: type) -> None:
    missing = [f.name for f in fields(cls) if f.name not in data and f.default is MISSING
               and f.default_factory is MISSING]
    if missing:
        raise _fail(where, f"missing field(s) {missing}")


@dataclass(frozen=True)
class NetworkSpec:
    """The deterministic actor: an MLP, optionally a recurrent cell and a second MLP, a linear head.

    Attributes:
        pre: hidden widths of the MLP before the recurrent cell (the whole MLP without one).
        cell: ``None``, ``"gru"`` or ``"lstm"`` (torch's ``GRUCell`` / one-layer ``LSTM``).
        cell_size: the cell's hidden size ``H`` (0 without a cell).
        post: hidden widths after the cell (empty without a cell).
        activation: ``"tanh"`` or ``"relu"``, after every hidden layer.
        squash: the action from the head's output ``m``: ``"clip"`` ``clip(m, -1, 1)``, ``"tanh"``
            ``tanh(m)``.
    """

    pre: tuple[int, ...] = (64, 64)
    cell: str | None = None
    cell_size: int = 0
    post: tuple[int, ...] = ()
    activation: str = "tanh"
    squash: str = "clip"

    def __post_init__(self) -> None:
        where = "network"
        object.__setattr__(self, "pre", _widths(f"{where}.pre", self.pre))
        object.__setattr__(self, "post", _widths(f"{where}.post", self.post))
        _choice(f"{where}.cell", self.cell, CELLS)
        _choice(f"{where}.activation", self.activation, ACTIVATIONS)
        _choice(f"{where}.squash", self.squash, SQUASHES)
        if self.cell is None:
            if self.cell_size != 0 or isinstance(self.cell_size, bool):
                raise _fail(f"{where}.cell_size", f"must be 0 without a cell, got {self.cell_size!r}")
            if self.post:
                raise _fail(f"{where}.post", f"must be empty without a cell, got {list(self.post)}")
        else:
            _int(f"{where}.cell_size", self.cell_size, 1)

    @staticmethod
    def from_json(data: Any) -> NetworkSpec:
        if not isinstance(data, Mapping):
            raise _fail("network", f"must be an object, got {type(data).__name__}")
        _check_keys("network", data, NetworkSpec)
        return NetworkSpec(**data)


@dataclass(frozen=True)
class ObservationSpec:
    """The observation the network reads, and the action mapping it was trained with.

    One *frame* is one agent's local observation (:mod:`consensus_env.observations`) re-laid to
    ``max_degree`` neighbour slots: ``x, r, e, x_nbr (D), r_nbr (D), mask (D)``, then ``prev_u`` if
    ``prev_action``, ``time`` if ``time_feature``, then one value per name of ``extras``. The
    network reads ``frame_stack`` frames, oldest first (of all ``joint_agents`` agents side by side
    for a centralised policy), so ``size = frame_stack * max(joint_agents, 1) * frame_size``.

    Attributes:
        size: the network's input size (validated against the fields above).
        max_degree: the neighbour slots ``D`` of a frame.
        prev_action, time_feature: the optional features of the frame.
        scale_free: trained on scale-free observations and actions ``u_i = min(kappa s_i, u_max) a_i``.
        action_gain: ``kappa`` (> 0 with ``scale_free``; 0.0 without).
        frame_stack: frames read at once (1: none).
        extras: names of one-value features appended to each frame by an interface (the env
            provides them in its ``obs_slices``), e.g. ``"base_action"``.
        joint_agents: 0 for a decentralised policy (one row per agent, the head outputs one action);
            ``n`` for a centralised one (one row per copy of the ``n`` agents, ``n`` actions).
    """

    size: int
    max_degree: int
    prev_action: bool
    time_feature: bool
    scale_free: bool
    action_gain: float
    frame_stack: int = 1
    extras: tuple[str, ...] = ()
    joint_agents: int = 0

    def __post_init__(self) -> None:
        where = "observation"
        _int(f"{where}.size", self.size, 1)
        _int(f"{where}.max_degree", self.max_degree, 1)
        _bool(f"{where}.prev_action", self.prev_action)
        _bool(f"{where}.time_feature", self.time_feature)
        _bool(f"{where}.scale_free", self.scale_free)
        object.__setattr__(self, "action_gain", _number(f"{where}.action_gain", self.action_gain, 0.0))
        if self.scale_free and self.action_gain <= 0:
            raise _fail(f"{where}.action_gain", f"must be > 0 with scale_free, got {self.action_gain!r}")
        _int(f"{where}.frame_stack", self.frame_stack, 1)
        _int(f"{where}.joint_agents", self.joint_agents, 0)
        if isinstance(self.extras, (str, bytes)) or not isinstance(self.extras, (tuple, list)) or not all(
                isinstance(e, str) and e for e in self.extras):
            raise _fail(f"{where}.extras", f"must be a list of feature names, got {self.extras!r}")
        object.__setattr__(self, "extras", tuple(self.extras))
        if len(set(self.extras)) != len(self.extras):
            raise _fail(f"{where}.extras", f"names must be distinct, got {list(self.extras)}")
        expected = self.frame_stack * max(self.joint_agents, 1) * self.frame_size
        if self.size != expected:
            raise _fail(f"{where}.size", f"must be frame_stack x max(joint_agents, 1) x frame_size = "
                        f"{self.frame_stack} x {max(self.joint_agents, 1)} x {self.frame_size} = {expected} "
                        f"for this layout, got {self.size}")

    @property
    def frame_size(self) -> int:
        """One agent's frame: ``3 + 3 D (+1 prev_u) (+1 time) + len(extras)``."""
        return 3 + 3 * self.max_degree + int(self.prev_action) + int(self.time_feature) + len(self.extras)

    @property
    def actions(self) -> int:
        """Actions per network row: 1, or ``joint_agents`` for a centralised policy."""
        return max(self.joint_agents, 1)

    @staticmethod
    def from_json(data: Any) -> ObservationSpec:
        if not isinstance(data, Mapping):
            raise _fail("observation", f"must be an object, got {type(data).__name__}")
        _check_keys("observation", data, ObservationSpec)
        _required("observation", data, ObservationSpec)
        return ObservationSpec(**data)


@dataclass(frozen=True)
class PolicySpec:
    """Everything a saved policy's use depends on (``policy.json``).

    Attributes:
        network, observation: :class:`NetworkSpec`, :class:`ObservationSpec`.
        task: the benchmark task id it was trained on (``"Ring10-v1"``), or ``None``.
        definition_hash: that task's ``Task.definition_hash()``, or ``None``.
        scenario: plain-JSON scenario options when trained without a task (else ``None``); the
            keys ``"dt"`` and ``"max_cycles"``, when present, are the training env's.
        interface: ``"learner"`` (acts on the env's own observations and actions) or
            ``"residual"`` (a correction on top of the controller named in ``residual``).
        residual: ``{"base": ..., "bound": ...}`` for the residual interface, else ``None``.
        normalizer: ``{"clip": c, "eps": e}`` when the weights hold ``obs_mean``, ``obs_var``.
        origin: where it came from: ``{"framework", "algo", "seed", "agent_steps", ...}``.
        versions: library versions at save time (:func:`consensus_env.policies.library_versions`).
    """

    network: NetworkSpec
    observation: ObservationSpec
    task: str | None = None
    definition_hash: str | None = None
    scenario: dict[str, Any] | None = None
    interface: str = "learner"
    residual: dict[str, Any] | None = None
    normalizer: dict[str, Any] | None = None
    origin: dict[str, Any] = field(default_factory=dict)
    versions: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.network, NetworkSpec):
            raise _fail("network", f"must be a NetworkSpec, got {type(self.network).__name__}")
        if not isinstance(self.observation, ObservationSpec):
            raise _fail("observation", f"must be an ObservationSpec, got {type(self.observation).__name__}")
        for name in ("task", "definition_hash"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value):
                raise _fail(name, f"must be a non-empty string or null, got {value!r}")
        if self.definition_hash is not None and self.task is None:
            raise _fail("definition_hash", "needs a task")
        _choice("interface", self.interface, INTERFACES)
        object.__setattr__(self, "scenario", _optional_dict("scenario", self.scenario))
        object.__setattr__(self, "residual", _optional_dict("residual", self.residual))
        if (self.interface == "residual") != (self.residual is not None):
            raise _fail("residual", f"must be an object exactly when interface is 'residual', got "
                        f"{self.residual!r} with interface {self.interface!r}")
        norm = _optional_dict("normalizer", self.normalizer)
        if norm is not None:
            unknown = sorted(set(norm) - {"clip", "eps"})
            if unknown or set(norm) != {"clip", "eps"}:
                raise _fail("normalizer", f"must be {{'clip': number > 0, 'eps': number >= 0}}, got {norm!r}")
            norm = {"clip": _number("normalizer.clip", norm["clip"], 0.0, strict=True),
                    "eps": _number("normalizer.eps", norm["eps"], 0.0)}
        object.__setattr__(self, "normalizer", norm)
        for name in ("origin", "versions"):
            value = getattr(self, name)
            if not isinstance(value, Mapping):
                raise _fail(name, f"must be an object, got {type(value).__name__}")
            object.__setattr__(self, name, _plain_json(name, dict(value)))

    def to_json(self) -> dict[str, Any]:
        """The ``policy.json`` object (``"format"`` included)."""
        out = asdict(self)
        out["network"]["pre"] = list(self.network.pre)
        out["network"]["post"] = list(self.network.post)
        out["observation"]["extras"] = list(self.observation.extras)
        return {"format": FORMAT, **out}

    @staticmethod
    def from_json(data: Any) -> PolicySpec:
        """The spec of a ``policy.json`` object (validated: :class:`InvalidParameterError`)."""
        if not isinstance(data, Mapping):
            raise _fail("policy", f"must be a JSON object, got {type(data).__name__}")
        fmt = data.get("format")
        if fmt != FORMAT:
            raise _fail("format", f"must be {FORMAT!r}, got {fmt!r}")
        body = {k: v for k, v in data.items() if k != "format"}
        _check_keys("policy", body, PolicySpec)
        _required("policy", body, PolicySpec)
        return PolicySpec(**{**body, "network": NetworkSpec.from_json(body["network"]),
                             "observation": ObservationSpec.from_json(body["observation"])})
