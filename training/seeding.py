"""The training seeds of a benchmark task's runs.

Row (environment) ``b`` of training seed ``s`` starts its episode stream at instance seed
``train_start + 1000 s + b`` (:func:`train_seed_base`), inside the task's train range: the rows of
two training seeds never share an instance seed. Every trainer of a task (the learner table,
:mod:`training.learners`, and the native learner, :mod:`training.native.train`) seeds its rows so.
"""

from __future__ import annotations

from consensus_env.benchmark import Task
from consensus_env.errors import InvalidParameterError

#: Engine rows per training seed at most (row ``b`` of seed ``s``: instance seed
#: ``train_start + 1000 s + b``).
SEED_STRIDE = 1000

__all__ = ["SEED_STRIDE", "train_seed_base"]


def train_seed_base(task: Task, seed: int, rows: int = 1) -> int:
    """The instance seed of row 0 of training seed ``seed`` on ``task`` (inside its train range)."""
    start, stop = task.train_seeds
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidParameterError(f"seed: must be an int >= 0, got {seed!r}")
    base = start + SEED_STRIDE * seed
    if base + rows > stop or rows > SEED_STRIDE:
        last = (stop - start) // SEED_STRIDE - 1
        raise InvalidParameterError(f"seed: must be in 0..{last} for {task.id} (rows <= {SEED_STRIDE}), "
                                    f"got {seed}")
    return base
