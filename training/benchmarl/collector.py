"""BenchMARL experiments built with TorchRL's current collector.

BenchMARL (1.5) builds its collector as ``torchrl.collectors.SyncDataCollector``, which the pinned
TorchRL (0.11) keeps only as a deprecated alias of ``Collector`` (a ``DeprecationWarning`` on every
experiment, training or reloaded). Inside :func:`current_collector` BenchMARL's experiment module
builds ``Collector`` itself: the same class under its current name.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def current_collector() -> Iterator[None]:
    """Within the block, BenchMARL's experiment module builds TorchRL's ``Collector`` (module
    docstring); where either name is missing (other versions), nothing changes."""
    import benchmarl.experiment.experiment as module
    import torchrl.collectors as collectors

    current = getattr(collectors, "Collector", None)
    legacy = getattr(module, "SyncDataCollector", None)
    if current is None or legacy is None:
        yield
        return
    module.SyncDataCollector = current
    try:
        yield
    finally:
        module.SyncDataCollector = legacy
