"""Re-laying an env's local observations to the frame a policy reads, through the env's own slices.

A policy trained with ``D`` neighbour slots reads, on a graph of maximum degree ``d <= D``, the
env's ``x, r, e`` and its ``d`` slots of ``x_nbr``, ``r_nbr``, ``mask``, each followed by ``D - d``
zero slots (mask 0: exactly what an agent with fewer neighbours shows), then the named one-value
features (``prev_u``, ``time``, an interface's extras) where the env's slices put them. The columns
come from :attr:`LocalObservation.slices <consensus_env.observations.LocalObservation.slices>` (or
an env's ``obs_slices``); nothing is recomputed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError
from consensus_env.observations import LocalObservation

#: The neighbour blocks of a frame, in order.
NEIGHBOUR_BLOCKS = ("x_nbr", "r_nbr", "mask")


def frame_index(slices: Mapping[str, slice], source_degree: int, max_degree: int,
                features: Sequence[str] = ()) -> NDArray[np.intp]:
    """Column of the source observation for each entry of the frame, ``-1`` for a zero slot.

    Raises:
        InvalidParameterError: ``source_degree > max_degree``, or a feature the slices lack (or
            wider than one value).
    """
    if source_degree > max_degree:
        raise InvalidParameterError(
            f"policy: trained with max_degree={max_degree} (neighbour slots), the env's graph has maximum "
            f"degree {source_degree}; use graphs of maximum degree <= {max_degree}")
    idx = [slices["x"].start, slices["r"].start, slices["e"].start]
    for name in NEIGHBOUR_BLOCKS:
        s = slices[name]
        idx += [*range(s.start, s.stop), *([-1] * (max_degree - source_degree))]
    for name in features:
        if name not in slices:
            raise InvalidParameterError(f"policy: reads the observation feature {name!r}, the env does not "
                                        f"provide it (its features: {sorted(slices)})")
        s = slices[name]
        if s.stop - s.start != 1:
            raise InvalidParameterError(f"policy: the observation feature {name!r} must be one value, the "
                                        f"env's has {s.stop - s.start}")
        idx.append(s.start)
    return np.asarray(idx, dtype=np.intp)


def take_frame(obs: NDArray[Any], index: NDArray[np.intp]) -> NDArray[Any]:
    """``obs (..., S)`` gathered by :func:`frame_index` (``-1`` reads 0), in ``obs``'s dtype."""
    padded = np.concatenate([obs, np.zeros((*obs.shape[:-1], 1), dtype=obs.dtype)], axis=-1)
    return padded[..., np.where(index >= 0, index, obs.shape[-1])]


def relayout(obs: NDArray[Any], source: LocalObservation, max_degree: int,
             features: Sequence[str] | None = None) -> NDArray[Any]:
    """``obs (..., source.size)`` re-laid to ``max_degree`` neighbour slots, then ``features``
    (default: the optional ``prev_u`` / ``time`` that ``source`` has, in that order):
    ``(..., 3 + 3 max_degree + len(features))`` in ``obs``'s dtype.

    Raises:
        InvalidParameterError: the source graph has more neighbours than ``max_degree``.
    """
    names = [n for n in ("prev_u", "time") if n in source.slices] if features is None else list(features)
    return take_frame(np.asarray(obs), frame_index(source.slices, source.max_degree, max_degree, names))
