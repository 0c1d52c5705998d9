"""Atomic writes of whole directories: readers see the old complete directory or the new one.

:func:`atomic_dir` fills a temporary sibling, fsyncs every file and the directory, then renames it
onto the final path (an existing one is replaced); Ctrl-C is held back around the rename
(:func:`sigint_held`) so an interrupt never leaves a half-renamed directory, and a failure removes
the temporary one. The saved policies (:mod:`consensus_env.policies`) and the training
checkpoints (``training.files``, ``training.checkpoint``) are written with it.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path


def fsync_file(path: Path) -> None:
    """fsync a regular file's contents."""
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
    """fsync a directory (its entries: a rename in it is durable afterwards); a no-op where
    directories cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def sigint_held() -> Iterator[None]:
    """Hold Ctrl-C back in the block: a SIGINT that arrives inside it is recorded and delivered to
    the previous handler as the block ends (``KeyboardInterrupt`` by default). Main thread only
    (where Python runs signal handlers); elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    old = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        if caught and callable(old):
            old(signal.SIGINT, None)
        elif caught and old == signal.SIG_DFL:
            raise KeyboardInterrupt


def atomic_dir(final: Path, writer: Callable[[Path], None]) -> Path:
    """Create directory ``final`` atomically: ``writer(tmp)`` fills a temporary sibling, each file
    is fsync'ed, then the directory is renamed onto ``final`` (an existing ``final`` is replaced)."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=final.parent))
    try:
        os.chmod(tmp, 0o755)  # mkdtemp makes it private
        writer(tmp)
        for p in tmp.iterdir():
            if p.is_file():
                fsync_file(p)
        fsync_dir(tmp)
        with sigint_held():
            if final.exists():
                trash = Path(tempfile.mkdtemp(prefix=".tmp-old-", dir=final.parent))
                os.replace(final, trash / final.name)
                os.replace(tmp, final)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(tmp, final)
        fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
