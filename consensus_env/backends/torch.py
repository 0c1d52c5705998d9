"""The torch backend: the core's step in torch, on the CPU or an accelerator (``cuda``).

``ConsensusCore(..., backend="torch", device=...)`` (and every environment with
``backend="torch"``) steps with :func:`bind_core`: the array-generic functions of
:mod:`consensus_env.dynamics` (the exact method's zero-order hold, or RK4 with the coefficients at
the stage times, lost links included) on tensors, the sparse neighbour sum as ``scatter_add``.
The same operations as the numpy backend, in the same order, so on the CPU the same results to
round-off (tested); on a GPU the sums run in another order, still to round-off.

The state stays where the core keeps it, numpy arrays on the host, and the core applies the
divergence guard (one rule for every backend). On the CPU the step reads and writes it in place
of tensors (``torch.from_numpy``: no copy); on another device each step copies ``x, r, u, t`` to
it and the new ``x, r`` and the bound check back, and the coefficient arrays (and the exact
method's transition matrices) once after each reset. What stays in numpy: validation, the
per-episode draws and the exact method's matrix exponentials at reset, and the rest of an
environment step (:func:`post_step`, :func:`observe` are the numpy reference's; :func:`bind_env`:
``None``).

Needs ``torch`` (the ``train`` extra). ``device=None`` picks ``"cuda"`` when torch sees a GPU,
else the CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from consensus_env.backends.base import CoreStepOutput
from consensus_env.backends.numpy import observe, post_step
from consensus_env.dynamics import (
    CoefficientArrays,
    coefficients_at,
    plant_rhs,
    reference_rhs,
    rk4_advance,
    within_bound,
    zoh_step,
)
from consensus_env.errors import InvalidParameterError

__all__ = ["CoreStepper", "bind_core", "bind_env", "default_device", "name", "observe", "post_step",
           "resolve_device"]

name = "torch"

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


class CoreStepper:
    """The torch step of one :class:`~consensus_env.core.ConsensusCore` (:func:`bind_core`):
    ``(x, r, u, t) -> CoreStepOutput`` on the core's numpy arrays, computed on ``device``."""

    def __init__(self, core: Any) -> None:
        self.core = core
        self.device = dev = resolve_device(core.device)
        self._host = dev.type == "cpu"
        g, b = core.graph, core.batch_size
        row = torch.as_tensor(np.array(g.row), device=dev)
        col = torch.as_tensor(np.array(g.col), device=dev)
        # (B, E) views for scatter_add_ / gather, much faster in torch than x[:, col]
        self._row_b, self._col_b = row.expand(b, -1), col.expand(b, -1)
        self._xi_dir, self._xi_diag = self._put(core.xi_dir), self._put(core.xi_diag)
        self._seen = -1  # the core's reset_count when the coefficients were last put on the device
        self._coeffs: Any = None  # CoefficientArrays of tensors
        self._zoh: Any = None
        self._psi_t: Any = None

    def _put(self, a: Array) -> torch.Tensor:
        """``a`` as a tensor on the device: on the CPU the same memory (a read-only array copied)."""
        if self._host:
            return torch.from_numpy(a if a.flags.writeable else a.copy())
        return torch.as_tensor(a, device=self.device)

    def _sync(self) -> None:
        """The coefficient arrays (and the exact method's matrices) as tensors, after a reset."""
        core = self.core
        if self._seen == core.reset_count:
            return
        self._coeffs = CoefficientArrays(*(self._put(a) for a in core.coeffs.arrays()))
        if core.method == "exact":
            self._zoh, self._psi_t = self._put(core.zoh), self._put(core.reference_transition)
        self._seen = core.reset_count

    def _nsum(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """The neighbour sum ``y_i = sum_{k: row_k = i} weight_k x_{col_k}`` (``scatter_add``)."""
        return torch.zeros_like(x).scatter_add_(1, self._row_b, weight * torch.gather(x, 1, self._col_b))

    def __call__(self, x: Array, r: Array, u: Array, t: Array) -> CoreStepOutput:
        core = self.core
        ok = np.isfinite(u)
        if not ok.all():
            return CoreStepOutput(x, r, t, np.ones(t.shape, np.bool_), int((~ok).any(axis=1).sum()), 0)
        self._sync()
        put = self._put
        with np.errstate(over="ignore"):  # (a float64 input beyond a float32 core's range: inf)
            u = np.asarray(u, dtype=core.dtype)
        with torch.no_grad():
            xt, rt, ut = put(x), put(r), put(u)
            if core.method == "exact":
                x_new, r_new = zoh_step(torch, self._zoh, self._psi_t, xt, rt, ut)
            else:
                c, amp, nsum = self._coeffs, core.coeffs.amplitude, self._nsum
                xi, diag = self._xi_dir, self._xi_diag
                link = None if core.link_up is None else put(core.link_up)
                x_new, r_new = rk4_advance(
                    lambda y, a, b: plant_rhs(nsum, y, ut, a, b), lambda v: reference_rhs(nsum, v, xi, diag),
                    xt, rt, put(t), core.dt / core.substeps, core.substeps,
                    lambda s: coefficients_at(torch, c, amp, s), core.coeffs.time_varying, link)
            within = within_bound(x_new, core.divergence_bound).cpu().numpy()
            x_np, r_np = x_new.cpu().numpy(), r_new.cpu().numpy()
        n_out = 0 if within.all() else int(within.size - np.count_nonzero(within))
        return CoreStepOutput(x_np, r_np, t + core.dt, within, 0, n_out)


def bind_core(core: Any) -> CoreStepper:
    """The torch step of ``core`` on ``core.device``."""
    return CoreStepper(core)


def bind_env(engine: Any) -> None:
    """No fused step: the engine composes its step from :func:`bind_core`, :func:`post_step` and
    :func:`observe`."""
    return None
