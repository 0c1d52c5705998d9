"""Network conditions of a scenario beyond the paper: link failures (:mod:`consensus_env.links`)
and imperfect neighbour information (:mod:`consensus_env.channels`), driven together for ``B``
rows by the env engine (which :func:`~consensus_env.simulate.simulate_batch` drives too).

Per row and step the order is fixed: the core steps with the current link state; the link
process accounts that state and draws the next one; the core gets it (``set_link_state``);
the channel records the new state and draws the next observation's noise. At reset: the
scenario's own draws (:meth:`Scenario.sample`), then the initial link state, then the first
observation's noise, all from the row's generator. Without link failures, noise, delay and
quantisation nothing here exists and nothing is drawn, so results are those of the plain path.

Integration: with a link process the plant matrix changes from step to step, so the exact
method's per-row ``Phi, Gamma`` (cached at reset) do not apply: ``method="auto"`` resolves to
``"rk4"`` (with the core's ``substeps``) and ``"exact"`` is refused
(:func:`consensus_env.core.make_core`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.channels import Channel, make_channel
from consensus_env.links import LinkProcess, make_link_process
from consensus_env.observations import LocalObservation

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

LINK_STAT_KEYS: tuple[str, ...] = ("link_connected_fraction", "link_mean_lambda2")
"""Info / metric keys of the per-episode link statistics (present only with a link model)."""


class NetworkConditions:
    """The link process and channel of ``B`` rows over one core (see the module docstring).

    Args:
        scenario: the :class:`~consensus_env.scenarios.Scenario` (its link and channel fields).
        core: the rows' :class:`~consensus_env.core.ConsensusCore` (gets the link state).
        bound: clip of received / measured values (the env's ``state_bound``).
    """

    def __init__(self, scenario: Any, core: Any, *, bound: float = np.inf) -> None:
        self.scenario = scenario
        self.core = core
        self.bound = float(bound)
        b = core.batch_size
        self.links: LinkProcess | None = make_link_process(scenario, batch_size=b, dt=core.dt)
        self.channel: Channel | None = make_channel(scenario, batch_size=b)
        self._full_mask = (scenario.graph.neighbor_table >= 0).astype(np.float64)  # (n, D)

    @staticmethod
    def active(scenario: Any) -> bool:
        """True when ``scenario`` has a link model or imperfect information."""
        return bool(scenario.link_model != "none" or make_channel(scenario, batch_size=1) is not None)

    def reset_rows(self, rows: IntArray, rngs: Sequence[np.random.Generator], x: FloatArray, r: FloatArray
                   ) -> None:
        """After ``core.reset_rows(rows, ...)``: initial link states and first noise of ``rows``
        (``rngs`` and ``x, r (k, n)`` aligned with them)."""
        rows = np.asarray(rows, dtype=np.intp)
        if self.links is not None:
            self.links.reset_rows(rows, rngs)
            self.core.set_link_state(self.links.directed())
        if self.channel is not None:
            self.channel.reset_rows(rows, x, r, rngs)

    def after_step(self, rows: IntArray, rngs: Sequence[np.random.Generator], x: FloatArray, r: FloatArray
                   ) -> None:
        """After ``core.step``: advance the links of ``rows`` (the live rows; ``rngs`` aligned),
        record ``x, r (B, n)`` of all rows, draw the noise of ``rows``."""
        rows = np.asarray(rows, dtype=np.intp)
        if self.links is not None:
            self.links.advance(rows, rngs)
            self.core.set_link_state(self.links.directed())
        if self.channel is not None:
            self.channel.push(x, r, rows, rngs)

    def mask(self, rows: IntArray | slice = slice(None)) -> NDArray[Any] | None:
        """``(k, n, D)`` observation mask of the current link states, or ``None`` (static)."""
        return None if self.links is None else self.links.observation_mask(rows)

    def observe(self, builder: LocalObservation, x: FloatArray, r: FloatArray,
                rows: IntArray | slice = slice(None), **kwargs: Any) -> NDArray[Any]:
        """``builder.build(x, r, **kwargs)`` of ``rows`` with the current link mask, the
        received neighbour values and the measured own state."""
        mask = self.mask(rows)
        obs = builder.build(x, r, mask=None if mask is None else mask.astype(builder.dtype), **kwargs)
        if self.channel is not None:
            m = self._full_mask[None] if mask is None else mask
            self.channel.apply(obs, builder.slices, x, r, m, rows, bound=self.bound)
        return obs

    def stats(self, rows: IntArray | slice = slice(None)) -> dict[str, FloatArray]:
        """Per-episode link statistics of ``rows`` (keys :data:`LINK_STAT_KEYS`), ``{}`` without links."""
        if self.links is None:
            return {}
        s = self.links.stats(rows)
        return {"link_connected_fraction": s["connected_fraction"], "link_mean_lambda2": s["mean_lambda2"]}
