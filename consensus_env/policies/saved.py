""":class:`SavedPolicy`: a policy's spec and weights, validated, with its numpy forward pass.

A ``SavedPolicy`` is what :func:`~consensus_env.policies.load_policy` returns and what
:func:`~consensus_env.policies.save_policy` writes; it can also be built in memory (a trainer's
snapshot). Construction checks every array against the spec (names, shapes, float32/float64,
finite values, ``obs_var >= 0``): a mismatch raises :class:`InvalidParameterError` naming the
array. :meth:`SavedPolicy.bind` makes it a controller of an env
(:class:`~consensus_env.policies.bound.BoundPolicy`).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.policies import network
from consensus_env.policies.bound import BoundPolicy
from consensus_env.policies.network import FloatArray, State
from consensus_env.policies.spec import PolicySpec

#: The dtypes a weight array may have.
WEIGHT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def check_weights(spec: PolicySpec, weights: Mapping[str, Any], where: str = "weights"
                  ) -> dict[str, NDArray[Any]]:
    """``weights`` as read-only arrays in their own dtype, each checked against ``spec``.

    Raises:
        InvalidParameterError: a missing, unknown, misshapen, non-float or non-finite array.
    """
    if not isinstance(weights, Mapping):
        raise InvalidParameterError(f"{where}: must be a mapping name -> array, got {type(weights).__name__}")
    obs = spec.observation
    shapes = network.weight_shapes(spec.network, obs.size, obs.actions,
                                   normalizer=spec.normalizer is not None)
    missing = [k for k in shapes if k not in weights]
    unknown = sorted(k for k in weights if k not in shapes)
    if missing or unknown:
        parts = ([f"missing {missing}"] if missing else []) + ([f"unknown {unknown}"] if unknown else [])
        raise InvalidParameterError(f"{where}: {'; '.join(parts)} for this spec (expected the arrays "
                                    f"{sorted(shapes)})")
    out: dict[str, NDArray[Any]] = {}
    for name, shape in shapes.items():
        value = weights[name]
        dtype = getattr(value, "dtype", None)
        if not isinstance(value, np.ndarray) or dtype not in WEIGHT_DTYPES:
            raise InvalidParameterError(f"{where}: {name} must be a float32 or float64 array, got "
                                        f"{type(value).__name__}{'' if dtype is None else f' of {dtype}'}")
        if value.shape != shape:
            raise InvalidParameterError(f"{where}: {name} has shape {value.shape}, the spec needs {shape}")
        if not np.all(np.isfinite(value)):
            raise InvalidParameterError(f"{where}: {name} holds NaN or inf")
        arr = np.array(value, copy=True)
        arr.setflags(write=False)
        out[name] = arr
    if "obs_var" in out and np.any(out["obs_var"] < 0):
        raise InvalidParameterError(f"{where}: obs_var must be >= 0")
    return out


class SavedPolicy:
    """A policy in the safe format: :class:`PolicySpec` + named arrays.

    Args:
        spec: the :class:`PolicySpec`.
        weights: name -> float32/float64 array (:mod:`consensus_env.policies.network`); copied.

    Attributes:
        spec: the spec; weights: the arrays as given (read-only), what :func:`save_policy` writes.
    """

    def __init__(self, spec: PolicySpec, weights: Mapping[str, Any]) -> None:
        if not isinstance(spec, PolicySpec):
            raise InvalidParameterError(f"spec: must be a PolicySpec, got {type(spec).__name__}")
        self.spec = spec
        self.weights: Mapping[str, NDArray[Any]] = MappingProxyType(check_weights(spec, weights))
        self._w: dict[str, FloatArray] = {k: v.astype(np.float64) for k, v in self.weights.items()}
        norm = spec.normalizer
        if norm is not None:
            self._mean = self._w["obs_mean"]
            self._std = np.sqrt(self._w["obs_var"] + norm["eps"])
            if not np.all(self._std > 0):
                raise InvalidParameterError("weights: obs_var + eps must be > 0 (a zero variance needs "
                                            "eps > 0)")
            self._clip = float(norm["clip"])

    def __repr__(self) -> str:
        s = self.spec
        return (f"SavedPolicy(task={s.task!r}, network={s.network}, observation size {s.observation.size}, "
                f"origin={s.origin})")

    def normalize(self, obs: FloatArray) -> FloatArray:
        """The network input of raw inputs ``obs (rows, size)``: the normaliser, if any."""
        if self.spec.normalizer is None:
            return obs
        z: FloatArray = np.clip((obs - self._mean) / self._std, -self._clip, self._clip)
        return z

    def initial_state(self, rows: int) -> State:
        """The recurrent state at an episode start (``None`` for an MLP)."""
        return network.zero_state(self.spec.network, rows)

    def forward(self, obs: Any, state: State = None) -> tuple[FloatArray, State]:
        """The deterministic actions ``(rows, A)`` in ``[-1, 1]`` (after the squash) and the next
        state, for raw inputs ``obs (rows, size)`` (normalised here) and the state (``None``: an
        episode start). Float64 math; ``A = 1`` unless the policy is centralised.

        Raises:
            InvalidParameterError: ``obs`` or ``state`` of the wrong shape, or ``obs`` not finite.
        """
        x = np.asarray(obs, dtype=np.float64)
        size = self.spec.observation.size
        if x.ndim != 2 or x.shape[1] != size:
            raise InvalidParameterError(f"obs: must have shape (rows, {size}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InvalidParameterError("obs: contains NaN or inf")
        return self._run(x, None if state is None else self._check_state(state, x.shape[0]))

    def _run(self, x: FloatArray, state: State) -> tuple[FloatArray, State]:
        """:meth:`forward` of checked inputs (``state`` ``None``: zeros)."""
        if state is None:
            state = network.zero_state(self.spec.network, x.shape[0])
        return network.forward(self.spec.network, self._w, self.normalize(x), state)

    def _check_state(self, state: State, rows: int) -> State:
        net = self.spec.network
        shape = (rows, net.cell_size)
        if net.cell is None:
            raise InvalidParameterError("state: this policy has no recurrent cell; pass state=None")
        parts = [state] if net.cell == "gru" else list(state) if isinstance(state, (tuple, list)) else []
        if len(parts) != (1 if net.cell == "gru" else 2):
            raise InvalidParameterError(f"state: an LSTM state is a pair (h, c) of shape {shape}")
        arrays = [np.asarray(p, dtype=np.float64) for p in parts]
        if any(a.shape != shape for a in arrays):
            raise InvalidParameterError(f"state: must have shape {shape}, got {[a.shape for a in arrays]}")
        return arrays[0] if net.cell == "gru" else (arrays[0], arrays[1])

    def bind(self, env: Any, *, task: Any = None) -> BoundPolicy:
        """A controller of ``env`` (:class:`~consensus_env.policies.bound.BoundPolicy`): refuses,
        in one line naming the first difference, an env whose observations or actions differ from
        the policy's, and a ``task`` other than the policy's."""
        return BoundPolicy(self, env, task=task)
