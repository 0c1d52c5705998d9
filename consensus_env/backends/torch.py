"""The torch backend of the batched core, for users with an accelerator (CUDA) or torch pipelines.

:class:`TorchConsensusCore` has :class:`~consensus_env.core.ConsensusCore`'s interface
(``reset_rows``, ``step``, ``coefficients``, ``set_link_state`` for link failures; state
``x, r (B, n)``, ``t (B,)``, ``diverged (B,)``)
with the state held as torch tensors on ``device``. It follows the numpy core's step exactly
(same methods, the same operation order, the same divergence guard), so on the CPU it gives the
numpy core's results to round-off (the tests check it); on a GPU the sums run in another order,
still to round-off.

What stays in numpy: validation, the per-episode coefficient draws and, for ``method="exact"``,
the per-row matrix exponentials at reset (a :class:`ConsensusCore` is kept as ``reference``
for exactly that; its own state is not stepped). Stepping is pure torch: no host transfer per step
unless ``u`` is a numpy array.

Needs ``torch`` (the ``train`` extra). ``device=None`` picks ``"cuda"`` when available, else CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from consensus_env.coefficients import CoefficientSample
from consensus_env.core import ConsensusCore
from consensus_env.dynamics import rk4_step
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import Graph

_DTYPES = {torch.float64: np.float64, torch.float32: np.float32}


def default_device() -> torch.device:
    """``cuda`` when a GPU is visible to torch, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class TorchConsensusCore:
    """``B`` copies of plant + reference model stepped in torch; see the module docstring.

    Args: as :class:`ConsensusCore` (``graph``, ``batch_size``, ``dt``, ``xi``, ``variation``,
    ``amplitude``, ``method``, ``kernel`` is always the edge list here, ``substeps``,
    ``divergence_bound``), plus ``dtype`` (``torch.float64`` or ``torch.float32``) and ``device``.

    Attributes: ``x, r (B, n)``, ``t (B,)`` (float64), ``diverged (B,)`` tensors on ``device``;
    ``method``, ``dt``, ``batch_size``, ``graph``, ``device``, ``dtype``.
    """

    def __init__(self, graph: Graph, *, batch_size: int, dt: float, xi: NDArray[np.float64] | None = None,
                 variation: str = "constant", amplitude: float = 0.0, method: str = "auto",
                 substeps: int = 1, divergence_bound: float = 1e6, dtype: torch.dtype = torch.float64,
                 device: str | torch.device | None = None) -> None:
        if dtype not in _DTYPES:
            raise InvalidParameterError(f"dtype: must be torch.float64 or torch.float32, got {dtype!r}")
        try:
            self.device = default_device() if device is None else torch.device(device)
        except (RuntimeError, TypeError):
            raise InvalidParameterError(f"device: not a torch device, got {device!r}") from None
        ref = ConsensusCore(graph, batch_size=batch_size, dt=dt, xi=xi, variation=variation,
                            amplitude=amplitude, method=method, kernel="sparse", substeps=substeps,
                            divergence_bound=divergence_bound, dtype=_DTYPES[dtype], backend="numpy")
        self.reference = ref
        self.graph = graph
        self.batch_size = ref.batch_size
        self.dt = ref.dt
        self.method = ref.method
        self.substeps = ref.substeps
        self.divergence_bound = ref.divergence_bound
        self.dtype = dtype
        self.coeffs = ref.coeffs
        dev = self.device
        b, n = self.batch_size, graph.n

        def put(a: NDArray[Any], dt: torch.dtype | None = None) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dt or dtype, device=dev)

        self._put = put
        self._row = torch.as_tensor(np.array(graph.row), device=dev)
        self._col = torch.as_tensor(np.array(graph.col), device=dev)
        self._row_b = self._row.expand(self.batch_size, -1)  # (B, E) views for scatter_add_ / gather,
        self._col_b = self._col.expand(self.batch_size, -1)  # much faster in torch than x[:, col]
        self._xi_dir = put(ref.xi_dir)
        self._xi_diag = put(ref.xi_diag)
        self.x = torch.zeros((b, n), dtype=dtype, device=dev)
        self.r = torch.zeros((b, n), dtype=dtype, device=dev)
        self.t = torch.zeros(b, dtype=torch.float64, device=dev)
        self.diverged = torch.zeros(b, dtype=torch.bool, device=dev)
        c = self.coeffs
        self._c = {name: put(getattr(c, name), torch.float64 if name == "omega" else None)
                   for name in ("alpha_bar", "beta_bar", "weight", "omega", "cos_phase_alpha",
                                "sin_phase_alpha", "cos_phase_beta", "sin_phase_beta")}
        if self.method == "exact":
            self._phi = put(ref.zoh[0])
            self._gamma = put(ref.zoh[1])
            self._psi_t = put(ref.reference_transition)
        self._link_up: torch.Tensor | None = None  # (B, E), set_link_state

    # ------------------------------------------------------------------ rows
    def reset_rows(self, rows: NDArray[np.intp], x0: NDArray[np.float64], samples: list[CoefficientSample]
                   ) -> None:
        """As :meth:`ConsensusCore.reset_rows` (validated there); copies the rows to ``device``."""
        rows = np.asarray(rows, dtype=np.intp).reshape(-1)
        ref = self.reference
        ref.reset_rows(rows, x0, samples)
        if rows.size == 0:
            return
        idx = torch.as_tensor(rows, device=self.device)
        x, r, t, div = self.x.clone(), self.r.clone(), self.t.clone(), self.diverged.clone()
        x0_t = self._put(np.asarray(x0, dtype=np.float64))
        x[idx], r[idx], t[idx], div[idx] = x0_t, x0_t, 0.0, False
        self.x, self.r, self.t, self.diverged = x, r, t, div
        for name, tensor in self._c.items():
            tensor[idx] = self._put(getattr(self.coeffs, name)[rows], tensor.dtype)
        if self.method == "exact":
            self._phi[idx] = self._put(ref.zoh[0, rows])
            self._gamma[idx] = self._put(ref.zoh[1, rows])

    def set_link_state(self, up: Any) -> None:
        """As :meth:`ConsensusCore.set_link_state` (validated there): ``up (B, E)`` in ``[0, 1]``
        multiplies ``beta`` at every stage of the following steps; ``None``: all links up."""
        self.reference.set_link_state(up)
        link = self.reference.link_up
        self._link_up = None if link is None else self._put(link)

    # ------------------------------------------------------------------ coefficients
    def _evaluate(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``alpha (B, n)``, ``beta (B, E)`` at ``t (B,)``: :meth:`CoefficientBatch.evaluate` in torch,
        ``beta`` times the link state when one is set."""
        alpha, beta = self._nominal(t)
        return (alpha, beta) if self._link_up is None else (alpha, beta * self._link_up)

    def _nominal(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c = self._c
        abar, bbar = c["alpha_bar"], c["beta_bar"]
        if not self.coeffs.time_varying:
            return abar, bbar
        arg = c["omega"] * t[:, None]  # (B, K) float64
        s, co = torch.sin(arg).to(self.dtype), torch.cos(arg).to(self.dtype)
        w, a = c["weight"], self.coeffs.amplitude

        def modes(cph: torch.Tensor, sph: torch.Tensor) -> torch.Tensor:
            acc = w[:, 0, None] * (s[:, 0, None] * cph[:, :, 0] + co[:, 0, None] * sph[:, :, 0])
            for k in range(1, w.shape[1]):
                acc = acc + w[:, k, None] * (s[:, k, None] * cph[:, :, k] + co[:, k, None] * sph[:, :, k])
            return acc

        return (abar * (1.0 + a * modes(c["cos_phase_alpha"], c["sin_phase_alpha"])),
                bbar * (1.0 + a * modes(c["cos_phase_beta"], c["sin_phase_beta"])))

    def coefficients(self) -> tuple[torch.Tensor, torch.Tensor]:
        """True ``alpha (B, n)``, ``beta (B, E)`` at the rows' current times (fresh tensors)."""
        with torch.no_grad():
            a, b = self._evaluate(self.t)
            return a.clone(), b.clone()

    # ------------------------------------------------------------------ step
    def _coupling(self, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """``y_i = sum_{k: row_k = i} weight_k x_{col_k}``, ``(B, n)``."""
        return torch.zeros_like(x).scatter_add_(1, self._row_b, weight * torch.gather(x, 1, self._col_b))

    def _rk4(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.dt / self.substeps
        x, r, t = self.x, self.r, self.t
        xi, diag = self._xi_dir, self._xi_diag

        def fx(v: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return -a * v + self._coupling(v, b) + u

        def fr(v: torch.Tensor) -> torch.Tensor:
            return self._coupling(v, xi) - v * diag

        for _ in range(self.substeps):
            a0, b0 = self._evaluate(t)
            a1, b1 = self._evaluate(t + 0.5 * h) if self.coeffs.time_varying else (a0, b0)
            a2, b2 = self._evaluate(t + h) if self.coeffs.time_varying else (a0, b0)
            x = rk4_step(fx, x, h, (a0, b0), (a1, b1), (a2, b2))
            r = rk4_step(fr, r, h, (), (), ())
            t = t + h
        return x, r

    def step(self, u: torch.Tensor | NDArray[Any]) -> torch.Tensor:
        """Advance every live row by ``dt`` under ``u (B, n)`` (tensor or array); returns the
        ``(B,)`` mask of rows that diverged in this step. Semantics of :meth:`ConsensusCore.step`.

        Raises:
            InvalidActionError: ``u`` of the wrong shape or not finite.
        """
        with torch.no_grad():
            u_t = torch.as_tensor(u, device=self.device).to(self.dtype)
            if tuple(u_t.shape) != tuple(self.x.shape):
                raise InvalidActionError("u: must have shape (batch_size, n_agents) = "
                                         f"{tuple(self.x.shape)}, got {tuple(u_t.shape)}")
            if not bool(torch.isfinite(u_t).all()):
                raise InvalidActionError("u: inputs must be finite, got NaN or inf")
            if self.method == "exact":
                x_new = (torch.bmm(self._phi, self.x[:, :, None])[:, :, 0]
                         + torch.bmm(self._gamma, u_t[:, :, None])[:, :, 0])
                r_new = torch.matmul(self.r[:, None, :], self._psi_t)[:, 0, :]
            else:
                x_new, r_new = self._rk4(u_t)
            within = (x_new.abs() <= self.divergence_bound).all(dim=1)  # False for NaN too
            was = self.diverged
            live = ~was
            newly = live & ~within
            if not bool(newly.any()) and not bool(was.any()):
                self.x, self.r, self.t = x_new, r_new, self.t + self.dt
                return newly
            cap = 2.0 * self.divergence_bound
            x_new = x_new.clamp(-cap, cap)  # +-inf -> +-cap; NaN stays NaN
            keep_x = live & ~torch.isnan(x_new).any(dim=1)
            self.x = torch.where(keep_x[:, None], x_new, self.x)
            self.r = torch.where(live[:, None], r_new, self.r)
            self.t = torch.where(live, self.t + self.dt, self.t)
            self.diverged = was | newly
            return newly

    def numpy_state(self) -> dict[str, NDArray[Any]]:
        """``x, r, t, diverged`` copied to host numpy arrays."""
        return {k: getattr(self, k).detach().cpu().numpy() for k in ("x", "r", "t", "diverged")}
