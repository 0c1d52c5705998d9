"""One family of exceptions for the package.

Every error raised on purpose by ``consensus_env`` derives from :class:`ConsensusEnvError`,
and also from the built-in class a caller would expect (``ValueError`` for a bad value,
``TypeError`` for an unknown keyword or a wrong type), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

from collections.abc import Iterable


class ConsensusEnvError(Exception):
    """Base class of all errors raised by consensus_env."""


class InvalidParameterError(ConsensusEnvError, ValueError):
    """A parameter has a value outside what is allowed; the message names both."""


class GraphError(InvalidParameterError):
    """A graph is malformed: disconnected, self-looped, asymmetric, too small, badly labelled."""


class MemoryLimitError(InvalidParameterError, MemoryError):
    """What a parameter asks for would not fit in memory (:mod:`consensus_env.limits`); the
    message names the parameter, the estimated size, the limit and how to override it."""


class UnknownParameterError(ConsensusEnvError, TypeError):
    """A keyword argument that the callee does not accept."""


class UnknownAttributeError(ConsensusEnvError, AttributeError):
    """An attribute or method name that the object does not have (``VecEnv.get_attr``,
    ``env_method``); an ``AttributeError``, so ``hasattr``-style checks keep working."""


class InvalidActionError(ConsensusEnvError, ValueError):
    """An action with the wrong shape, a non-finite value, or for an agent that is not live."""


class EpisodeEndedError(ConsensusEnvError, RuntimeError):
    """``step`` was called after the episode ended without a ``reset``."""


def reject_unknown(kwargs: Iterable[str], allowed: Iterable[str], where: str) -> None:
    """Raise :class:`UnknownParameterError` if ``kwargs`` holds a name not in ``allowed``."""
    allowed = sorted(set(allowed))
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise UnknownParameterError(
            f"{where} got unknown keyword argument(s) {unknown}; allowed: {allowed}"
        )
