"""Classical controllers run in each agent's own units: the scale-normalised wrapper.

:class:`ScaleNormalised` divides every state value an agent observes by its scale ``s_i``
(:func:`consensus_env.observations.local_scale`: the RMS of its own and its neighbours' initial
values, which it knows locally, ``env.obs_scale``), runs the wrapped controller on those values and
multiplies the controller's input by ``s_i`` (then clips by ``u_max``). A linear controller is
unchanged by this; the adaptive law becomes scale-equivariant: its update ``dw/dt = gamma x e``
grows with the square of the state's scale, so one learning rate cannot suit initial states of
``0.1`` and ``10``, while in the agent's own units ``gamma`` means the same for both. It is the
benchmark tasks' ``adaptive-tuned`` (the learned policies get the same scale).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from baselines.base import BaseController, ControlContext

__all__ = ["ScaleNormalised"]

#: The inner controller's ``u_max``: a power of two, so ``u = a * _UNIT`` recovers its input
#: exactly (nothing is clipped inside; the wrapper clips by the true ``u_max``).
_UNIT = 2.0**64
_STATE_FIELDS = ("x", "r", "e", "x_nbr", "r_nbr")


class ScaleNormalised:
    """``make_inner(ctx)``'s controller in each agent's units (module docstring).

    Args:
        env: the env the controller acts in (``scenario``, ``dt``, ``max_cycles``, ``u_max``,
            ``observation_builder`` with plain values, ``core``, and ``obs_scale (B, n)``).
        make_inner: builds the wrapped controller from an env-like context.
    """

    def __init__(self, env: Any, make_inner: Callable[[ControlContext], BaseController]) -> None:
        self._env = env
        ctx = ControlContext(scenario=env.scenario, dt=float(env.dt), max_cycles=int(env.max_cycles),
                             u_max=_UNIT, observation_builder=env.observation_builder,
                             core=getattr(env, "core", None))
        self.inner = make_inner(ctx)
        self.observation_builder = env.observation_builder
        self.u_max = float(env.u_max)
        sl = self.observation_builder.slices
        self._cols = np.concatenate([np.arange(sl[f].start, sl[f].stop) for f in _STATE_FIELDS])

    def reset(self) -> None:
        self.inner.reset()

    def predict(self, observation: NDArray[Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float64], Any]:
        """Actions ``(B n, 1)`` for observations ``(B n, S)`` (rows = agents, as the env's rows)."""
        obs = np.array(observation, dtype=np.float64)
        scale = np.asarray(self._env.obs_scale, dtype=np.float64).reshape(-1)  # (B n,)
        obs[:, self._cols] /= scale[:, None]
        a, state = self.inner.predict(obs, state, episode_start, deterministic)
        u = np.asarray(a, dtype=np.float64).reshape(-1) * _UNIT * scale
        return np.clip(u / self.u_max, -1.0, 1.0).reshape(-1, 1), state

    def estimates(self) -> dict[str, NDArray[np.float64]]:
        est: dict[str, NDArray[np.float64]] = getattr(self.inner, "estimates", dict)()
        return est
