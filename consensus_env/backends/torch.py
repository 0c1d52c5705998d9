"""The torch backend: the core's step in torch, on the CPU or an accelerator (``cuda``).

``ConsensusCore(..., backend="torch", device=...)`` (and every environment with
``backend="torch"``) steps with :func:`bind_core`: the numpy backend's step
(:class:`consensus_env.backends.numpy.CoreStepper`, the array-generic functions of
:mod:`consensus_env.dynamics`) on tensors, the sparse neighbour sum as ``scatter_add``: on the
CPU the numpy backend's results to round-off (tested); on a GPU the sums run in another order,
still to round-off.

The state stays numpy arrays on the host, and the core applies the divergence guard (one rule
for every backend). On the CPU the step views them as tensors (``torch.from_numpy``: no copy);
on another device each step copies ``x, r, u, t`` to it and the new ``x, r`` back, and the
coefficient arrays (and the exact method's transition matrices) once after each reset. The rest
of an environment step is the numpy reference's (:func:`post_step`, :func:`observe`;
:func:`bind_env`: ``None``). Needs ``torch``; ``device=None`` picks ``"cuda"`` when torch sees a
GPU, else the CPU.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from consensus_env.backends import numpy as numpy_backend
from consensus_env.backends.base import CoreStepOutput
from consensus_env.dynamics import CoefficientArrays, coefficients_at
from consensus_env.errors import InvalidParameterError

name = "torch"
post_step, observe = numpy_backend.post_step, numpy_backend.observe  # (the engine's numpy parts)

Array = NDArray[Any]


def default_device() -> torch.device:
    """``cuda`` when a GPU is visible to torch, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: Any) -> torch.device:
    """``device`` as a :class:`torch.device` (``None``: :func:`default_device`), or
    :class:`InvalidParameterError`."""
    if device is None:
        return default_device()
    try:
        return torch.device(device)
    except (RuntimeError, TypeError):
        raise InvalidParameterError(f"device: not a torch device, got {device!r}") from None


class CoreStepper(numpy_backend.CoreStepper):
    """The torch step of one :class:`~consensus_env.core.ConsensusCore` (:func:`bind_core`): the
    numpy backend's step on tensors on ``device``."""

    xp = torch

    def __init__(self, core: Any) -> None:
        self.device = dev = resolve_device(core.device)
        self._host = dev.type == "cpu"
        row = torch.as_tensor(np.array(core.graph.row), device=dev)
        col = torch.as_tensor(np.array(core.graph.col), device=dev)
        # (B, E) views for scatter_add_ / gather, much faster in torch than x[:, col]
        self._row_b, self._col_b = row.expand(core.batch_size, -1), col.expand(core.batch_size, -1)
        self._seen = -1  # the core's reset_count when the coefficients were last put on the device
        self._coeffs: Any = None  # CoefficientArrays of tensors
        self._zoh_t: tuple[Any, Any] = (None, None)
        super().__init__(core)

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> CoreStepOutput:
        with torch.no_grad():  # (no autograd bookkeeping per operation)
            return super().__call__(x, r, u, t)

    def _put(self, a: Array) -> torch.Tensor:
        """``a`` as a tensor on the device: on the CPU the same memory (a read-only array copied)."""
        if self._host:
            return torch.from_numpy(a if a.flags.writeable else a.copy())
        return torch.as_tensor(a, device=self.device)

    def _get(self, a: torch.Tensor) -> Array:
        return a.cpu().numpy()

    def _nsum(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The neighbour sum ``y_i = sum_{k: row_k = i} weight_k x_{col_k}`` (``scatter_add``)."""
        return torch.zeros_like(x).scatter_add_(1, self._row_b, weight * torch.gather(x, 1, self._col_b))

    def _sync(self) -> None:
        """The coefficient arrays (and the exact method's matrices) as tensors, after a reset."""
        core = self.core
        if self._seen != core.reset_count:
            self._coeffs = CoefficientArrays(*(self._put(a) for a in core.coeffs.arrays()))
            if core.method == "exact":
                self._zoh_t = self._put(core.zoh), self._put(core.reference_transition)
            self._seen = core.reset_count

    def _coefficients(self) -> Callable[[Any], tuple[Any, Any]]:
        self._sync()
        c, amp = self._coeffs, self.core.coeffs.amplitude
        return lambda t: coefficients_at(torch, c, amp, t)

    def _zoh(self) -> tuple[Any, Any]:
        self._sync()
        return self._zoh_t


def bind_core(core: Any) -> CoreStepper:
    """The torch step of ``core`` on ``core.device``."""
    return CoreStepper(core)


def bind_env(engine: Any) -> None:
    """No fused step: the engine composes its step from :func:`bind_core`, :func:`post_step` and
    :func:`observe`."""
    return None
