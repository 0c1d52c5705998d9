"""How every console entry point runs: parsed arguments, torch's threads, an exit status and at most
one line on stderr.

:func:`main` parses the command line into the command's ``Args`` dataclass (declared beside the
command, :mod:`training.args` builds the parser), calls its ``validate()`` if it has one, then
``body(args)`` through :func:`run`; :func:`run` is that last part alone.

========================================  ======  =============================================
what happened                              exit    stderr
========================================  ======  =============================================
success                                    0       nothing
bad input (:class:`ConsensusEnvError`,     2       ``PROG: error: MESSAGE`` (the first line of
argparse), an OS error (disk full, a                the message)
permission), a size that cannot fit
(``MemoryError``), input nested too deep
(``RecursionError``)
Ctrl-C (``KeyboardInterrupt``)             130     ``PROG: interrupted``; outputs are written
                                                   atomically, so none is half-written
========================================  ======  =============================================

argparse's own usage errors and ``--help`` exit through ``SystemExit`` as usual (status 2 / 0).
Anything else is a bug and keeps its traceback.

:func:`run` sets torch's threads first (:mod:`training.threads`), once, for whatever the command then
does with torch.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

from consensus_env.errors import ConsensusEnvError
from training.args import first_line, parse
from training.threads import set_torch_threads

T = TypeVar("T")

#: Exit status of a usage error (argparse's convention).
USAGE = 2
#: Exit status after Ctrl-C (128 + SIGINT, the shell's convention).
INTERRUPTED = 130
__all__ = ["INTERRUPTED", "USAGE", "first_line", "main", "run"]


def run(prog: str, body: Callable[[], int | None], *, os_hint: str = "") -> int:
    """Set torch's threads, call ``body()`` and turn the expected failures into an exit status and
    one line on stderr (see the module docstring); ``os_hint`` is appended to the line of an
    ``OSError``."""
    try:
        set_torch_threads()
        status = body()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return INTERRUPTED
    except ConsensusEnvError as exc:
        print(f"{prog}: error: {first_line(exc)}", file=sys.stderr)
        return USAGE
    except OSError as exc:
        print(f"{prog}: error: {first_line(exc)}{os_hint}", file=sys.stderr)
        return USAGE
    except MemoryError:
        print(f"{prog}: error: out of memory; ask for a smaller run (fewer seeds, agents or steps)",
              file=sys.stderr)
        return USAGE
    except RecursionError:
        print(f"{prog}: error: input nested too deeply", file=sys.stderr)
        return USAGE
    return 0 if status is None else int(status)


def main(prog: str, args_cls: type[T], body: Callable[[T], int | None], argv: Sequence[str] | None = None, *,
         description: str | None = None, os_hint: str = "", parser: Callable[..., T] | None = None) -> int:
    """A console entry point: ``argv`` (default ``sys.argv[1:]``) parsed into ``args_cls`` (its
    ``--help`` from the dataclass; ``description`` on top), its ``validate()`` called when it has
    one, then ``body(args)``, all through :func:`run`. ``parser(argv)`` replaces the plain parse
    (a command whose arguments also come from a file, ``consensus-train --resume``)."""
    def whole() -> int | None:
        args: Any = parser(argv) if parser is not None else parse(args_cls, argv, prog, description)
        validate = getattr(args, "validate", None)
        if callable(validate):
            validate()
        return body(args)

    return run(prog, whole, os_hint=os_hint)
