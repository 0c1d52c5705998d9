"""The batched dynamics core: plant and reference model, shape ``(B, n)``. numpy/scipy (numba optional).

Plant (paper eq. (1)) and reference model (eq. (3), Remark 2)::

    dx_i/dt = -alpha_i(t) x_i + sum_{j~i} beta_ij(t) x_j + u_i
    dr_i/dt = -sum_{j~i} xi_ij (r_i - r_j),            r(0) = x(0)

A step advances every row over ``dt`` with ``u`` held constant (zero-order hold):

* ``method="exact"`` (constant coefficients): ``x+ = Phi x + Gamma u`` with
  ``[[Phi, Gamma], [0, I]] = expm([[A, I], [0, 0]] dt)``, cached per row at reset; the
  reference model uses ``expm(-L_xi dt)``, cached once. Dense, ``O(n^2)`` per row-step.
* ``method="rk4"``: classical RK4 with ``substeps`` per step, the coefficients evaluated at
  the stage times ``t, t + h/2, t + h``. Edge-list (sparse) kernel, cost linear in edges,
  or a dense one for small ``n``.
* ``method="auto"``: exact for constant coefficients when ``n <= 64``, else RK4.

The step's functions (right-hand sides, coefficients, RK4, zero-order hold, the guard) are in
:mod:`consensus_env.dynamics`. A backend (``backend=``, :mod:`consensus_env.backends`) steps the
core: ``"numpy"`` (the reference), ``"numba"`` (compiled), ``"torch"`` (on tensors, ``device=``);
``"auto"`` (default) picks numba when it is installed. All give the same results to round-off,
and row ``b``'s result never depends on ``B``. Whatever the backend, the state is numpy arrays on
the host and the core applies the divergence guard (:func:`consensus_env.dynamics.guard`).

Divergence guard: a row whose ``|x|`` exceeds ``divergence_bound`` (or would become
non-finite) during a step is flagged in :attr:`ConsensusCore.diverged`; that step still counts
(its ``t`` advances by ``dt``) and ``x`` holds the step's result clipped to ``+-cap``,
``cap = min(2 divergence_bound, the dtype's largest finite value)`` (an overflow to inf becomes
``+-cap``; a row whose result is NaN keeps its previous state). From then on the row is frozen
(``x``, ``r``, ``t`` unchanged) until it is reset. So ``|x| <= cap`` always: no NaN or inf is
ever stored, downstream quantities (float32 observations, squared-error rewards) stay finite for
any sane bound, and no floating-point warning escapes. The reference model cannot diverge: a
core whose reference step would be unstable or inaccurate is refused when it is built
(:func:`check_reference`).

``step`` and ``reset_rows`` never write into the arrays they handed out: they bind new
``x, r, t, diverged`` arrays, so a reference taken before a call is a snapshot.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from consensus_env import limits
from consensus_env.backends import BACKENDS, CoreResult, CoreStep, get_backend, resolve_backend
from consensus_env.checks import brief, check_choice, check_dt, is_integer, real_value, real_vector
from consensus_env.coefficients import CoefficientBatch, CoefficientSample, FloatArray
from consensus_env.dynamics import RK4_STABILITY, guard, guard_cap, plant_matrix, zoh_discretise
from consensus_env.errors import InvalidActionError, InvalidParameterError
from consensus_env.graphs import Graph

if TYPE_CHECKING:
    from consensus_env.scenarios import Scenario

METHODS = ("auto", "exact", "rk4")
KERNELS = ("auto", "dense", "sparse")
EXACT_MAX_AGENTS = 64
DENSE_MAX_AGENTS = 32

__all__ = [
    "DENSE_MAX_AGENTS", "EXACT_MAX_AGENTS", "KERNELS", "MAX_REFERENCE_RATE", "METHODS", "ConsensusCore",
    "check_reference", "make_core", "plant_matrix", "reference_lambda_max", "zoh_discretise",
]


#: Largest ``dt * lambda_max(L_xi)`` of the exact method's reference step ``expm(-L_xi dt)``: the
#: matrix exponential's error grows like ``1e-17 * dt * lambda_max`` (scaling and squaring), so up
#: to this bound the reference model is accurate to about ``1e-11`` per step; far beyond it
#: (``dt * lambda_max ~ 1e15``) the result is wrong by tens of percent and then overflows.
MAX_REFERENCE_RATE = 1e6


def reference_lambda_max(graph: Graph, xi: FloatArray, upper_bound: float = math.inf) -> float:
    """``lambda_max(L_xi)`` of the reference Laplacian (``xi (m,)`` per undirected edge), or
    Gershgorin's bound ``2 max_i sum_j xi_ij`` when that is at most ``upper_bound`` (then the
    exact value is not needed); ``inf`` when the weighted degrees overflow."""
    deg = np.zeros(graph.n)
    with np.errstate(over="ignore"):
        np.add.at(deg, graph.edges[:, 0], xi)
        np.add.at(deg, graph.edges[:, 1], xi)
        gershgorin = 2.0 * float(deg.max())
    if not math.isfinite(gershgorin):
        return math.inf
    if gershgorin <= upper_bound:
        return gershgorin
    if graph.n <= 512:
        return float(np.linalg.eigvalsh(graph.laplacian(xi))[-1])
    import scipy.sparse
    import scipy.sparse.linalg

    idx = np.arange(graph.n)
    lap = scipy.sparse.csr_matrix((np.concatenate([-xi[graph.undirected_index], deg]),
                                   (np.concatenate([graph.row, idx]), np.concatenate([graph.col, idx]))),
                                  shape=(graph.n, graph.n))
    return float(scipy.sparse.linalg.eigsh(lap, k=1, which="LA", return_eigenvectors=False)[0])


def check_reference(graph: Graph, xi: FloatArray, dt: float, method: str, substeps: int) -> None:
    """Raise :class:`InvalidParameterError` when the (known) reference model ``dr/dt = -L_xi r``
    cannot be stepped by ``dt``: ``dt lambda_max(L_xi) >`` :data:`MAX_REFERENCE_RATE` (the exact
    step loses its accuracy and, far beyond, overflows to NaN; RK4 would need that many
    substeps), or RK4 steps ``h = dt / substeps`` with ``h lambda_max(L_xi) >``
    :data:`RK4_STABILITY` (its numerical solution grows without bound, which the plant's
    divergence guard would not catch)."""
    rk4_limit = RK4_STABILITY * substeps / dt
    limit = min(MAX_REFERENCE_RATE / dt, math.inf if method == "exact" else rk4_limit)
    lam = reference_lambda_max(graph, xi, upper_bound=limit)
    if lam <= limit:
        return
    rate = dt * lam
    if not rate <= MAX_REFERENCE_RATE:
        raise InvalidParameterError(
            f"xi, dt: dt * lambda_max(L_xi) = {rate:.4g} exceeds {MAX_REFERENCE_RATE:g} (the reference model "
            f"settles within a tiny fraction of one step, and its transition matrix expm(-L_xi dt) loses "
            f"its accuracy); use a smaller dt or smaller reference weights xi"
        )
    raise InvalidParameterError(
        f"dt, substeps: RK4 steps of dt/substeps = {dt / substeps:g} s cannot integrate the reference model "
        f"on this graph (h * lambda_max(L_xi) = {rate / substeps:.4g} > {RK4_STABILITY:.4f}: its states "
        f"would grow without bound); use substeps >= {math.ceil(rate / RK4_STABILITY)}, a smaller dt, or "
        f"method='exact' (constant coefficients)"
    )


class ConsensusCore:
    """``B`` independent copies of plant + reference model on one graph.

    State (read-only outside the core): ``x, r (B, n)``, time ``t (B,)`` in seconds,
    ``diverged (B,)`` bool, ``any_diverged`` (``diverged.any()``). Rows are (re)initialised with
    :meth:`reset_rows` and all rows advance together with :meth:`step`. What the backends read
    (read-only): ``coeffs`` (the coefficient batch), ``xi_dir (E,)`` and ``xi_diag (n,)``
    (reference weights per directed edge and their row sums), ``link_up``, and for the exact method
    ``zoh (2, B, n, n)`` (``Phi, Gamma`` per row, written at reset) and ``reference_transition
    (n, n)`` (``expm(-L_xi dt)^T``); ``reset_count`` (how many :meth:`reset_rows` calls have
    changed rows: a backend that copies the coefficients to a device refreshes them when it changes).

    Args:
        graph: the (plant and reference) graph.
        batch_size: ``B``.
        dt: step length in seconds, ``> 0``.
        xi: reference weights per undirected edge ``(m,)``, symmetric and positive; default 1.
        variation, amplitude: time variation of the coefficients (see ``coefficients``).
        method: ``"auto" | "exact" | "rk4"``; ``exact`` needs constant coefficients.
        kernel: ``"auto" | "dense" | "sparse"`` for RK4's coupling sums (``auto``: sparse with the
            numba and torch backends, else dense for ``n <= 32``); the numba backend compiles the
            sparse kernel, ``dense`` runs in numpy (the torch backend refuses it).
        substeps: RK4 substeps per step.
        divergence_bound: ``|x|`` beyond which a row is flagged diverged and frozen.
        dtype: ``np.float64`` (default) or ``np.float32``.
        backend: ``"auto" | "numpy" | "numba" | "torch"`` (see the module docstring);
            :attr:`backend` is the one in use.
        device: the torch backend's device (``None``: ``cuda`` when torch sees a GPU, else the
            CPU); no other backend takes one.
    """

    def __init__(self, graph: Graph, *, batch_size: int, dt: float, xi: FloatArray | None = None,
                 variation: str = "constant", amplitude: float = 0.0, method: str = "auto",
                 kernel: str = "auto", substeps: int = 1, divergence_bound: float = 1e6,
                 dtype: Any = np.float64, backend: str = "auto", device: Any = None) -> None:
        if not isinstance(graph, Graph):
            raise InvalidParameterError(f"graph: must be a consensus_env Graph, got {type(graph).__name__}")
        if not is_integer(batch_size) or batch_size < 1:
            raise InvalidParameterError(f"batch_size: must be an int >= 1, got {brief(batch_size)}")
        dt = check_dt(dt)
        check_choice("method", method, METHODS)
        check_choice("kernel", kernel, KERNELS)
        check_choice("backend", backend, BACKENDS)
        if not is_integer(substeps) or substeps < 1:
            raise InvalidParameterError(f"substeps: must be an int >= 1, got {brief(substeps)}")
        if not (math.isfinite(real_value(divergence_bound)) and divergence_bound > 0):
            raise InvalidParameterError(f"divergence_bound: must be a finite number > 0, "
                                        f"got {brief(divergence_bound)}")
        try:
            ok_dtype = dtype is not None and np.dtype(dtype) in (np.dtype(np.float64), np.dtype(np.float32))
        except (TypeError, ValueError):
            ok_dtype = False
        if not ok_dtype:
            raise InvalidParameterError(f"dtype: must be float64 or float32, got {brief(dtype)}")
        constant = isinstance(variation, str) and variation == "constant"  # (as CoefficientBatch decides)
        varying = not constant and real_value(amplitude) != 0.0
        limits.check_work(graph.n, graph.num_directed_edges, batch_size=batch_size, substeps=substeps,
                          method=method if method != "auto" else "exact" if not varying
                          and graph.n <= EXACT_MAX_AGENTS else "rk4")  # (before anything is allocated)
        self.graph = graph
        self.batch_size = int(batch_size)
        self.dt = float(dt)
        self.dtype = np.dtype(dtype)
        self.substeps = int(substeps)
        self.divergence_bound = float(divergence_bound)
        #: where the guard clips a diverging row: ``2 divergence_bound``, at most the dtype's largest value
        self._cap = guard_cap(self.divergence_bound, self.dtype)
        xi_u = np.ones(graph.m) if xi is None else real_vector(xi)
        if xi_u is None or xi_u.shape != (graph.m,) or not np.all(np.isfinite(xi_u)) or np.any(xi_u <= 0):
            raise InvalidParameterError(
                f"xi: must be {graph.m} finite positive weights, one per undirected edge; got {brief(xi)}"
            )
        self.xi = xi_u
        self.xi_dir = xi_u[graph.undirected_index].astype(self.dtype)  # (E,)
        self.xi_diag = np.add.reduceat(self.xi_dir, graph.indptr[:-1])  # (n,)
        self.coeffs = CoefficientBatch(self.batch_size, graph, variation, amplitude, self.dtype)
        backend = resolve_backend(backend)
        if device is not None and backend != "torch":
            raise InvalidParameterError(f"device: only the torch backend runs on a device (backend "
                                        f"{backend!r}); got device={brief(device)}")
        self.device = device
        if method == "exact" and self.coeffs.time_varying:
            raise InvalidParameterError("method: 'exact' needs constant coefficients; use 'rk4'")
        if method == "auto":
            method = "exact" if not self.coeffs.time_varying and graph.n <= EXACT_MAX_AGENTS else "rk4"
        self.method = method
        check_reference(graph, xi_u, self.dt, method, self.substeps)
        if kernel == "auto":
            kernel = "sparse" if backend in ("numba", "torch") or graph.n > DENSE_MAX_AGENTS else "dense"
        self.kernel = kernel
        if method == "rk4" and kernel == "dense":
            if backend == "torch":
                raise InvalidParameterError("kernel: the torch backend steps the edge list; use "
                                            "kernel='sparse' or 'auto' ('dense' runs in numpy)")
            backend = "numpy"  # (the numba backend compiles the edge list only)
        self.backend = backend
        self.any_diverged = False
        b, n = self.batch_size, graph.n
        self.x = np.zeros((b, n), dtype=self.dtype)
        self.r = np.zeros((b, n), dtype=self.dtype)
        self.t = np.zeros(b, dtype=np.float64)
        self.diverged = np.zeros(b, dtype=bool)
        self.link_up: FloatArray | None = None  # (B, E) link state, set_link_state (None = all up)
        self.reset_count = 0
        if method == "exact":
            self.zoh = np.zeros((2, b, n, n), dtype=self.dtype)  # Phi, Gamma: one block, one kernel argument
            psi_t = scipy.linalg.expm(-graph.laplacian(self.xi) * self.dt).T  # r+ = r @ psi_t
            self.reference_transition = np.ascontiguousarray(psi_t, dtype=self.dtype)
        self._stepper = get_backend(backend).bind_core(self)

    @property
    def stepper(self) -> CoreStep:
        """The backend's step of this core, ``(x, r, u, t) -> CoreStepOutput`` (before the guard:
        :meth:`commit` stores its result)."""
        return self._stepper

    def __getstate__(self) -> dict[str, Any]:
        """The core's state without its backend step (bound to this core's arrays): a copy or
        an unpickled core binds its own."""
        state = self.__dict__.copy()
        del state["_stepper"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._stepper = get_backend(self.backend).bind_core(self)

    # ------------------------------------------------------------------ rows
    def reset_rows(self, rows: NDArray[np.intp], x0: FloatArray, samples: list[CoefficientSample]
                   ) -> None:
        """Start rows ``rows (k,)`` at ``x = r = x0 (k, n)``, ``t = 0`` with the given coefficients.

        Raises:
            InvalidParameterError: rows out of range, ``x0`` of the wrong shape or not finite, or
                samples that do not fit (one per row, shapes of this graph and variation).
        """
        rows = np.asarray(rows, dtype=np.intp).reshape(-1)
        b, n = self.batch_size, self.graph.n
        if rows.size and (rows.min() < 0 or rows.max() >= b):
            raise InvalidParameterError(f"rows: must be row indices in 0..{b - 1}, got {rows.tolist()}")
        x0 = np.asarray(x0, dtype=np.float64)
        if x0.shape != (rows.size, n):
            raise InvalidParameterError(f"x0: must have shape (len(rows), n) = {(rows.size, n)}, "
                                        f"got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise InvalidParameterError("x0: initial states must be finite")
        self.coeffs.assign(rows, samples)
        if rows.size == 0:
            return
        x, r, t, div = self.x.copy(), self.r.copy(), self.t.copy(), self.diverged.copy()
        x[rows] = x0
        r[rows] = x0
        t[rows] = 0.0
        div[rows] = False
        self.x, self.r, self.t, self.diverged = x, r, t, div
        self.any_diverged = bool(div.any())
        self.reset_count += 1
        if self.method == "exact":
            a = plant_matrix(self.graph, self.coeffs.alpha_bar[rows].astype(np.float64),
                             self.coeffs.beta_bar[rows].astype(np.float64))
            phi, gamma = zoh_discretise(a, self.dt)  # per row: rows may differ in coefficients
            with np.errstate(over="ignore", invalid="ignore"):
                self.zoh[0, rows] = phi
                self.zoh[1, rows] = gamma

    def coefficients(self) -> tuple[FloatArray, FloatArray]:
        """True ``alpha (B, n)``, ``beta (B, E)`` at the rows' current times (privileged).

        Fresh arrays: writing into them does not change the core."""
        alpha, beta = self.coeffs.evaluate(self.t)
        if not self.coeffs.time_varying:  # evaluate returns the stored arrays themselves
            alpha, beta = alpha.copy(), beta.copy()
        if self.link_up is not None:
            beta = beta * self.link_up
        return alpha, beta

    def set_link_state(self, up: Any) -> None:
        """Link state ``up (B, E)`` per directed edge, in ``[0, 1]`` (1 up, 0 down; ``None``: all
        up): it multiplies ``beta`` at every RK4 stage of the following steps and in
        :meth:`coefficients`, until changed (``reset_rows`` keeps it). Link switching changes the
        plant matrix, so the exact method (transition matrices cached at reset) refuses it.
        ``consensus_env.links`` drives it; a lost undirected link sets both directions to 0."""
        if up is None:
            self.link_up = None
            return
        if self.method == "exact":
            raise InvalidParameterError("link_up: the 'exact' method caches the plant's transition matrices "
                                        "at reset and cannot follow link changes; use method='rk4'")
        arr = np.asarray(up, dtype=self.dtype)
        shape = (self.batch_size, self.graph.num_directed_edges)
        if arr.shape != shape or not (np.all(arr >= 0) and np.all(arr <= 1)):
            raise InvalidParameterError(f"link_up: must be {shape} = (batch_size, E) values in [0, 1]")
        self.link_up = arr

    # ------------------------------------------------------------------ step
    def step(self, u: FloatArray) -> NDArray[np.bool_]:
        """Advance every live row by ``dt`` under the held input ``u (B, n)``.

        Rows already diverged stay frozen. Returns the ``(B,)`` mask of rows that diverged
        during this step.

        Raises:
            InvalidActionError: ``u`` is not of shape ``(B, n)`` or not finite.
        """
        u = np.asarray(u)
        if u.shape != self.x.shape:
            raise InvalidActionError(f"u: must have shape (batch_size, n_agents) = {self.x.shape}, "
                                     f"got {u.shape}")
        out = self._stepper(self.x, self.r, u, self.t)
        if out.n_bad:
            raise InvalidActionError("u: inputs must be finite, got NaN or inf")
        newly = self.commit(out)
        return np.zeros(self.batch_size, dtype=bool) if newly is None else newly

    def commit(self, step: CoreResult) -> NDArray[np.bool_] | None:
        """Store the result of this core's :attr:`stepper` (a step of finite inputs; a
        :class:`~consensus_env.backends.CoreStepOutput`, or the environments' fused
        :class:`~consensus_env.backends.StepOutput`, which steps the core too), through the
        divergence guard; returns the rows that diverged in this step, or ``None`` when the guard
        had nothing to do (no row out of bound, none diverged before). :meth:`step` is stepper +
        commit."""
        if not step.n_out and not self.any_diverged:  # the common case: nothing to guard
            self.x, self.r, self.t = step.x, step.r, step.t
            return None
        return self._guard(step.x, step.r, step.within)

    def _guard(self, x_new: FloatArray, r_new: FloatArray, within: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Commit a step in which some row left the bound or some row was already diverged
        (:func:`~consensus_env.dynamics.guard`)."""
        with np.errstate(over="ignore", invalid="ignore"):
            self.x, self.r, self.t, self.diverged, newly = guard(np, self.x, self.r, self.t, self.diverged,
                                                                 x_new, r_new, within, self.dt, self._cap)
        self.any_diverged = bool(self.diverged.any())
        return newly


#: The local error bound of the substeps ``substeps="auto"`` picks: per RK4 substep ``h``, the
#: truncation error of every mode ``z = h lambda`` is at most ``|z|^5 / 120 e^|z|`` (the Taylor
#: remainder of ``e^z - T_4(z)``) times the state's scale, and ``AUTO_LOCAL_ERROR`` bounds it.
AUTO_LOCAL_ERROR = 1e-6
#: The largest ``h Lambda`` meeting :data:`AUTO_LOCAL_ERROR`: the root of ``z^5 / 120 e^z =
#: AUTO_LOCAL_ERROR``, rounded down.
AUTO_STEP_RATE = 0.1592
#: The most substeps ``"auto"`` picks; a scenario that needs more is refused (a smaller ``dt``).
MAX_AUTO_SUBSTEPS = 10_000


def plant_rate_bound(scenario: Scenario) -> float:
    """A bound on the plant's rates over every instance of ``scenario``: ``(1 + A) max_i (|alpha_i|
    + sum_j |beta_ij|) + omega`` -- the infinity norm of ``A(t) = -diag(alpha) + B(beta)`` (which
    bounds its spectral radius) with the coefficients at their largest (``|alpha_i| <= d_i
    max|alpha_range|`` and ``|beta_ij| <= max|beta_range|`` when drawn, the fixed values otherwise;
    ``(1 + A)`` with time variation, whose frequency ``omega`` adds its own rate). Lost links only
    lower it."""
    g = scenario.graph
    if scenario.alpha is not None:
        alpha = np.abs(np.asarray(scenario.alpha, dtype=np.float64))
    else:
        alpha = g.degrees * max(abs(v) for v in scenario.alpha_range)
    if scenario.beta is not None:
        beta = np.add.reduceat(np.abs(np.asarray(scenario.beta, dtype=np.float64)), g.indptr[:-1])
    else:
        beta = g.degrees * max(abs(v) for v in scenario.beta_range)
    if not scenario.time_varying:
        return float(np.max(alpha + beta))
    return (1.0 + scenario.amplitude) * float(np.max(alpha + beta)) + float(scenario.frequency)


def auto_substeps(scenario: Scenario, dt: float) -> int:
    """The fewest RK4 substeps per step of ``dt`` that keep every substep's local error within
    :data:`AUTO_LOCAL_ERROR` (so also stable): the smallest ``s`` with ``(dt / s) Lambda <=``
    :data:`AUTO_STEP_RATE`, ``Lambda = max(plant_rate_bound(scenario), lambda_max(L_xi))``
    (Gershgorin's bound of the reference Laplacian first, its exact value only when that bound asks
    for more than one substep).

    Raises:
        InvalidParameterError: more than :data:`MAX_AUTO_SUBSTEPS` would be needed, or the
            reference step is beyond :data:`MAX_REFERENCE_RATE` (:func:`check_reference`).
    """
    xi = scenario.xi_array()
    check_reference(scenario.graph, xi, dt, "exact", 1)  # dt * lambda_max(L_xi) within MAX_REFERENCE_RATE
    plant = plant_rate_bound(scenario)
    ref = reference_lambda_max(scenario.graph, xi)  # Gershgorin's bound
    if ref > plant and dt * ref > AUTO_STEP_RATE:  # it sets the substeps: the exact lambda_max instead
        ref = reference_lambda_max(scenario.graph, xi, upper_bound=max(plant, AUTO_STEP_RATE / dt))
    rate = max(plant, ref)
    need = max(1, math.ceil(dt * rate / AUTO_STEP_RATE)) if math.isfinite(dt * rate) else math.inf
    if need > MAX_AUTO_SUBSTEPS:
        source = ("the reference model's weights xi" if ref >= plant else
                  "the plant's coefficients alpha / alpha_range, beta / beta_range, amplitude, frequency")
        raise InvalidParameterError(
            f"substeps: 'auto' would need {need:g} RK4 substeps per step of dt={dt:g} s: the scenario's "
            f"rates reach {rate:.4g}/s (set by {source}) for a local error <= {AUTO_LOCAL_ERROR:g}; at most "
            f"{MAX_AUTO_SUBSTEPS} are picked: use a smaller dt or smaller rates, or give substeps explicitly"
        )
    return int(need)


def make_core(scenario: Scenario, batch_size: int, dt: float, method: str = "auto",
              substeps: int | str = 1, **kwargs: Any) -> ConsensusCore:
    """The :class:`ConsensusCore` of ``scenario`` (its graph, reference weights, coefficient
    model and divergence bound) for ``batch_size`` rows stepped by ``dt`` seconds: the one place a
    scenario becomes a core (the env engine, hence ``simulate``, and the benchmarks build it here).

    ``method`` as :class:`ConsensusCore`; with a link model (``scenario.link_model != "none"``)
    the plant matrix changes every step, so ``"auto"`` resolves to ``"rk4"`` and ``"exact"``
    (transition matrices cached per episode) is refused. ``substeps``: an int, or ``"auto"``
    (:func:`auto_substeps`; 1 for the exact method). ``kwargs``: the core's other arguments
    (``kernel``, ``dtype``, ``backend``, ``device``).
    """
    if scenario.link_model != "none":
        if method == "exact":
            raise InvalidParameterError(
                f"method: 'exact' caches the plant's transition matrices per episode, but link_model="
                f"{scenario.link_model!r} changes the plant every step; use method='rk4' or 'auto'"
            )
        if method == "auto":
            method = "rk4"
    if substeps == "auto":
        exact = method == "exact" or (method == "auto" and not scenario.time_varying
                                      and scenario.n_agents <= EXACT_MAX_AGENTS)
        substeps = auto_substeps(scenario, check_dt(dt)) if not exact else 1  # (exact: none needed)
    return ConsensusCore(scenario.graph, batch_size=batch_size, dt=dt, xi=scenario.xi_array(),
                         variation=scenario.variation,
                         amplitude=scenario.amplitude if scenario.time_varying else 0.0, method=method,
                         substeps=substeps, divergence_bound=scenario.divergence_bound,  # type: ignore[arg-type]
                         **kwargs)
