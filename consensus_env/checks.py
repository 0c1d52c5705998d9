"""Argument checks shared by every layer: the one seed rule, the one step-length rule, and the
one-line summary of a value that every error message shows.

* :func:`check_seed`: a seed is ``None`` or an int ``>= 0``, a Python or numpy integer; bools,
  negatives, floats, strings and everything else are refused with
  :class:`~consensus_env.errors.InvalidParameterError` ("seed: must be None or an int >= 0 ...").
  Every view (PettingZoo parallel and AEC, Gymnasium, vector, SB3 adapter, TorchRL env) and
  :func:`~consensus_env.simulate.simulate` apply it.
* :func:`check_dt`: a step length is a finite real number ``> 0`` (an int beyond float64's range
  is refused, not overflowed).
* :func:`brief`: ``repr(value)`` on one line and short (an array by its shape and dtype when it is
  large), so that no message spans lines or embeds a multi-line numpy repr.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from consensus_env.errors import InvalidParameterError

#: Longest value summary :func:`brief` returns (characters).
BRIEF_CHARS = 80
#: Largest finite float64: the upper end of every "finite number" range.
FLOAT_MAX = float(np.finfo(np.float64).max)


def brief(value: Any, limit: int = BRIEF_CHARS) -> str:
    """``repr(value)`` on one line of at most about ``limit`` characters: an array (anything with a
    ``shape`` and a ``dtype``: numpy, torch) of more than 8 entries as its type, shape and dtype, an
    int of many digits by its leading digits and length, anything else with its whitespace
    collapsed and cut at ``limit``."""
    shape, dtype = getattr(value, "shape", None), getattr(value, "dtype", None)
    if shape is not None and dtype is not None and not isinstance(value, (np.generic, type)):
        try:
            size = math.prod(int(s) for s in shape)
        except (TypeError, ValueError):
            size = -1
        if size > 8 or size < 0:
            return f"{type(value).__name__} of shape {tuple(shape)} and dtype {dtype}"
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        digits = str(abs(value))
        return f"{'-' if value < 0 else ''}{digits[:12]}... (an int of {len(digits)} digits)"
    try:
        text = repr(value)
    except Exception:  # a repr that fails must not hide the error being reported
        text = f"<{type(value).__name__}>"
    text = " ".join(text.split())
    return text if len(text) <= limit else f"{text[: limit - 3]}..."


def real_value(value: Any) -> float:
    """``value`` as a float when it is a real number (a Python or numpy int or float, not a bool):
    ``inf`` / ``-inf`` for an int beyond float64's range; NaN for anything else (arrays, strings,
    ``None``), so that one ``math.isfinite`` test refuses every non-number."""
    if not isinstance(value, (int, float, np.integer, np.floating)) or isinstance(value, (bool, np.bool_)):
        return math.nan
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def real_vector(value: Any) -> NDArray[np.float64] | None:
    """``value`` (a number, a sequence or an array of real numbers) as a flat float64 array, or
    ``None`` where it is not one: strings and bytes (not sequences of numbers), bools, complex
    numbers (their imaginary part would be dropped), ragged or non-numeric sequences."""
    if isinstance(value, (str, bytes)):
        return None
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf" and raw.dtype != object:
            return None
        return raw.astype(np.float64).ravel()  # (object arrays: each entry must convert)
    except (TypeError, ValueError, OverflowError):
        return None


def check_choice(name: str, value: Any, choices: Any) -> str:
    """``value`` if it is one of the strings ``choices``; any other value (another type, an array,
    an unhashable object) is an :class:`InvalidParameterError` naming ``name`` and the choices."""
    if not isinstance(value, str) or value not in choices:
        raise InvalidParameterError(f"{name}: must be one of {list(choices)}, got {brief(value)}")
    return str(value)


def is_integer(value: Any) -> bool:
    """Whether ``value`` is a Python or numpy integer (not a bool)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def check_seed(seed: Any, name: str = "seed", also: str = "") -> int | None:
    """``seed`` as ``None`` or a Python int ``>= 0``: the one seed rule of every view and of
    ``simulate``. ``also`` names further forms the caller accepts itself (for the message only,
    e.g. ``" or a list of 4 such seeds"``).

    Raises:
        InvalidParameterError: a bool, a negative int, a float, a string or any other object.
    """
    if seed is None:
        return None
    if not is_integer(seed) or seed < 0:
        raise InvalidParameterError(f"{name}: must be None or an int >= 0{also}, got {brief(seed)}")
    return int(seed)


def check_dt(dt: Any, name: str = "dt") -> float:
    """``dt`` as a float: a real number (not a bool), finite in float64 and ``> 0``.

    Raises:
        InvalidParameterError: anything else, naming ``name`` and the allowed range.
    """
    value = real_value(dt)
    if not (math.isfinite(value) and value > 0):
        raise InvalidParameterError(f"{name}: must be a finite number > 0 and <= {FLOAT_MAX:.2g} seconds, "
                                    f"got {brief(dt)}")
    return value
