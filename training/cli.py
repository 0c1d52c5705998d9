"""How every console entry point ends: an exit status and at most one line on stderr.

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
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from consensus_env.errors import ConsensusEnvError

#: Exit status of a usage error (argparse's convention).
USAGE = 2
#: Exit status after Ctrl-C (128 + SIGINT, the shell's convention).
INTERRUPTED = 130


def first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def run(prog: str, body: Callable[[], int | None], *, os_hint: str = "") -> int:
    """Call ``body()`` and turn the expected failures into an exit status and one line on stderr
    (see the module docstring); ``os_hint`` is appended to the line of an ``OSError``."""
    try:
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
