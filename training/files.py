"""The one file writer of every CLI: atomic for files, pass-through for streams, checked up front.

:func:`write_text` / :func:`write_bytes` / :func:`write_json` / :func:`save_with` write an output
path according to what it is:

=============================================  ==================================================
the path                                        what is written
=============================================  ==================================================
absent, or a regular file                       a temporary sibling, fsync'ed, then
                                                :func:`os.replace`: readers see the old complete
                                                file or the new complete one, never a part
a symlink to a regular file (or a dangling one)  the link's target, atomically as above; the link
                                                stays a link
a character device (a tty, ``/dev/null``)       written through (opened for appending), as a
                                                shell redirection would; never replaced
``/dev/stdout``, ``/dev/fd/N``, ``/proc/*/fd``  written through the caller's open file (whatever
and links to them                               it is, a pipe included), after flushing
                                                ``sys.stdout``
a named pipe (FIFO), a directory, a socket, a   refused up front: :class:`OutputPathError` (a FIFO
block device                                    blocks its writer until a reader opens it, so an
                                                output to one could hang after all the work;
                                                ``--json /dev/stdout | READER`` pipes instead)
=============================================  ==================================================

An atomic write holds Ctrl-C back from the temporary file's creation to its rename or removal,
so an interrupt never leaves a half-written output or a stray temporary file; it is raised as
soon as the write is done. :func:`check_writable` runs the same classification before any
work, plus a probe write that fails on a full disk or a file-size limit.
"""

from __future__ import annotations

import json
import os
import re
import stat
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.atomic import fsync_file, sigint_held
from consensus_env.errors import InvalidParameterError

#: Bytes of the probe file that checks an output folder before a run (one block: an empty file
#: can still be created on a full disk).
PROBE_BYTES = 4096


class OutputPathError(InvalidParameterError):
    """An output path that cannot be written: a directory, a socket, a block device."""


def default_file_mode() -> int:
    """``0o666`` minus the process umask: the mode ``open(path, "w")`` would give."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# ---------------------------------------------------------------------------- what a path is
#: Paths that name an open file descriptor of the process (``/dev/stdout`` links to one).
_FD_PATH = re.compile(r"^(/proc/(self|thread-self|\d+)(/task/\d+)?/fd/\d+|/dev/fd/\d+|/dev/std(in|out|err))$")


def _link_chain(path: Path) -> list[str]:
    """``path`` and every symlink hop after it (absolute strings; at most 40 hops)."""
    chain = [os.path.abspath(path)]
    for _ in range(40):
        cur = chain[-1]
        if not os.path.islink(cur):
            break
        nxt = os.readlink(cur)
        chain.append(os.path.normpath(os.path.join(os.path.dirname(cur), nxt)))
    return chain


def output_kind(path: str | os.PathLike[str], what: str = "output") -> tuple[str, Path]:
    """``(kind, target)``: ``"atomic"`` with the regular file (or absent path) to replace, or
    ``"through"`` with the path to open for appending.

    Raises:
        OutputPathError: ``path`` is a named pipe, a directory, a socket or a block device.
    """
    p = Path(path)
    chain = _link_chain(p)
    if any(_FD_PATH.match(c) for c in chain):
        return "through", p  # the caller's own open file: never replaced, whatever it is
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):  # absent (or a dangling link: create its target)
        return "atomic", Path(chain[-1])
    except OSError as exc:
        raise OutputPathError(f"{what}: cannot use {p} ({exc.strerror or exc})") from None
    mode = st.st_mode
    if stat.S_ISREG(mode):
        return "atomic", Path(os.path.realpath(p))
    if stat.S_ISCHR(mode):
        return "through", p
    if stat.S_ISFIFO(mode):
        raise OutputPathError(f"{what}: {p} is a named pipe (FIFO), which blocks until a reader opens it; "
                              "give a file path, or /dev/stdout piped into the reader")
    kind = ("a directory" if stat.S_ISDIR(mode) else "a socket" if stat.S_ISSOCK(mode)
            else "a block device" if stat.S_ISBLK(mode) else "not a regular file")
    raise OutputPathError(f"{what}: {p} is {kind}; give a file path (/dev/stdout or a terminal works too)")


# ---------------------------------------------------------------------------- writing
def save_with(path: str | os.PathLike[str], save: Callable[[Path], None], *, what: str = "output") -> Path:
    """Write ``path`` with ``save(file)``, which writes a complete file at the path it gets
    (a temporary sibling for an atomic write, ``path`` itself for a pass-through one). Returns
    ``path``. Raises :class:`OutputPathError` for a path that cannot be written."""
    kind, target = output_kind(path, what)
    if kind == "through":
        sys.stdout.flush()
        save(target)
        return Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with sigint_held():
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        os.close(fd)
        try:
            save(Path(tmp))
            fsync_file(Path(tmp))  # complete on disk before it becomes visible
            os.chmod(tmp, default_file_mode())  # mkstemp makes 0600; give the usual permissions
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return Path(path)


def write_bytes(path: str | os.PathLike[str], data: bytes, *, what: str = "output") -> Path:
    """Write ``data`` to ``path`` (atomically, or through a stream: see the module docstring)."""
    kind, target = output_kind(path, what)
    if kind == "through":
        sys.stdout.flush()
        with open(target, "ab") as f:
            f.write(data)
        return Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    with sigint_held():
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())  # complete on disk before it becomes visible
            os.chmod(tmp, default_file_mode())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str, *, what: str = "output") -> Path:
    """Write ``text`` (UTF-8) to ``path``; see :func:`write_bytes`."""
    return write_bytes(path, text.encode("utf-8"), what=what)


def json_default(obj: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays, tuples, sets and paths."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (tuple, set)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | os.PathLike[str], obj: Any, *, indent: int = 2, what: str = "output") -> Path:
    """Write ``obj`` as indented, key-sorted JSON (no NaN or infinity) with a final newline."""
    text = json.dumps(obj, indent=indent, sort_keys=True, allow_nan=False, default=json_default) + "\n"
    return write_text(path, text, what=what)


# ---------------------------------------------------------------------------- checks before a run
def check_writable(path: str | os.PathLike[str], what: str, *, directory: bool = False,
                   probe_bytes: int = 0) -> None:
    """Fail early, naming ``what``, unless ``path`` can be written: an output file (or, with
    ``directory=True``, a folder to write files in; created if missing). For a file or a folder a
    temporary probe of ``probe_bytes`` bytes is written, fsync'ed and removed in the folder, so a
    full disk or a file-size limit fails here; a stream (a terminal, an open file descriptor) must be
    writable.

    Raises:
        OutputPathError: a named pipe, directory, socket or block device given as a file.
        InvalidParameterError: the folder cannot be created or written.
    """
    if not directory:
        kind, target = output_kind(path, what)
        if kind == "through":
            if not os.access(target, os.W_OK):
                raise InvalidParameterError(f"{what}: cannot write to {path} (permission denied)")
            return
        folder = target.parent
    else:
        folder = Path(path)
        if folder.exists() and not folder.is_dir():
            raise OutputPathError(f"{what}: {folder} is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".probe-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                block = b"\0" * min(max(probe_bytes, 0), 1 << 16)
                left = probe_bytes
                while left > 0:
                    f.write(block[:left])
                    left -= len(block)
                f.flush()
                os.fsync(f.fileno())
        finally:
            Path(tmp).unlink(missing_ok=True)
    except OSError as exc:
        raise InvalidParameterError(
            f"{what}: cannot write in {folder} ({exc.strerror or exc}); it must be a writable folder "
            f"with free space{f' (at least {probe_bytes} bytes)' if probe_bytes else ''}"
        ) from None
