"""Torch's threads in every command: one count, set once.

:func:`torch_threads`: ``CONSENSUS_ENV_TORCH_THREADS`` if set, else ``OMP_NUM_THREADS`` if set,
else ``min(4, cores)``, and 1 on a machine of at most 2 cores: torch's own default (one thread
per core) makes the small networks of this benchmark many times slower there (SB3 PPO on 2 cores
trained about 25x slower with 2 threads than with 1). :func:`set_torch_threads` applies it without
importing torch: at once when torch is imported, else right after its first import, so a command
that never uses torch never loads it. Every console entry point calls it
(:func:`training.cli.run`), and every ``--help`` ends with :data:`HELP_NOTE`.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import types
from collections.abc import Sequence

from consensus_env.errors import InvalidParameterError

#: The environment variable that sets torch's threads in every command.
THREADS_ENV = "CONSENSUS_ENV_TORCH_THREADS"
#: The most threads the default gives torch.
MAX_DEFAULT_THREADS = 4
#: The line of every ``--help`` that says how torch's threads are chosen.
HELP_NOTE = (f"torch threads: ${THREADS_ENV} or $OMP_NUM_THREADS if set, else min({MAX_DEFAULT_THREADS}, "
             "cores), 1 on <= 2 cores")


def torch_threads() -> int:
    """Torch's intra-op threads in every command (module docstring).

    Raises:
        InvalidParameterError: ``CONSENSUS_ENV_TORCH_THREADS`` or ``OMP_NUM_THREADS`` is set to
            something other than an integer >= 1.
    """
    for name in (THREADS_ENV, "OMP_NUM_THREADS"):
        raw = os.environ.get(name, "").strip()
        if raw:
            if not (raw.isascii() and raw.isdigit()) or int(raw) < 1:
                raise InvalidParameterError(f"{name}: must be an integer >= 1 (torch threads), got {raw!r}")
            return int(raw)
    cores = os.cpu_count() or 1
    return 1 if cores <= 2 else min(MAX_DEFAULT_THREADS, cores)


class _SetThreadsOnImport(importlib.abc.MetaPathFinder):
    """Calls ``torch.set_num_threads(n)`` right after ``torch`` is first imported."""

    def __init__(self, threads: int) -> None:
        self.threads = threads

    def find_spec(self, name: str, path: Sequence[str] | None,
                  target: types.ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if name != "torch":
            return None
        sys.meta_path.remove(self)  # (the spec below is found by the other finders)
        spec = importlib.util.find_spec("torch")
        if spec is None or spec.loader is None:
            return spec
        loader, threads = spec.loader, self.threads
        exec_module = loader.exec_module

        def exec_and_set(module: types.ModuleType) -> None:
            exec_module(module)
            module.set_num_threads(threads)

        loader.exec_module = exec_and_set  # type: ignore[method-assign]
        return spec


def set_torch_threads(threads: int | None = None) -> int:
    """Give torch ``threads`` (default :func:`torch_threads`) intra-op threads: now if torch is
    imported, else when it is first imported. Returns the count."""
    n = torch_threads() if threads is None else int(threads)
    for finder in [f for f in sys.meta_path if isinstance(f, _SetThreadsOnImport)]:
        sys.meta_path.remove(finder)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
    else:
        sys.meta_path.insert(0, _SetThreadsOnImport(n))
    return n
