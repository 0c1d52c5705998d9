"""Atomic training checkpoints that survive ``SIGKILL``.

A checkpoint is a directory ``OUT/checkpoints/ckpt_<timesteps:012d>/`` holding

==========================  ============================================================
file                        content
==========================  ============================================================
``model.zip``               the SB3 model: weights, optimiser state, ``num_timesteps``
``vecnormalize.pkl``        the :class:`~stable_baselines3.common.vec_env.VecNormalize`
                            statistics (observation and return running moments)
``replay_buffer.pkl``       off-policy algorithms only (SAC, TD3)
``rng.pkl``                 RNG states: python ``random``, numpy's global state, torch
``args.json``               the training arguments
``meta.json``               ``{"timesteps": ..., "format": 1, ...}``; written last
==========================  ============================================================

Atomicity: everything is written into a temporary sibling directory ``.tmp-*``, each file
fsync'ed, then the directory is renamed into place with :func:`os.replace` (atomic on POSIX
within one file system) and the parent directory fsync'ed. A run killed at any instant leaves
either the complete new checkpoint or none of it; leftover ``.tmp-*`` directories are ignored
and swept by the next save. :func:`latest_checkpoint` only returns directories that have a
``meta.json`` whose ``timesteps`` matches the directory name.
"""

from __future__ import annotations

import json
import os
import pickle
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.errors import InvalidParameterError
from training.files import atomic_dir, write_json

FORMAT = 1
PREFIX = "ckpt_"
MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
REPLAY_FILE = "replay_buffer.pkl"
RNG_FILE = "rng.pkl"
ARGS_FILE = "args.json"
META_FILE = "meta.json"
#: The policy bundle of a finished SB3 run (``OUT/final``) and of an RLlib run (``OUT/final_rllib``).
FINAL_DIR = "final"
RLLIB_FINAL_DIR = "final_rllib"


def checkpoint_root(out_dir: str | os.PathLike[str]) -> Path:
    """``OUT/checkpoints``."""
    return Path(out_dir) / "checkpoints"


def rng_state() -> dict[str, Any]:
    """The global RNG states SB3 draws from: python ``random``, numpy, torch."""
    import torch

    return {"python": random.getstate(), "numpy": np.random.get_state(),  # noqa: NPY002 (SB3 uses it)
            "torch": torch.get_rng_state()}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` saved."""
    import torch

    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])


def save_checkpoint(out_dir: str | os.PathLike[str], *, model: Any, vec_normalize: Any | None,
                    args: dict[str, Any], timesteps: int, extra: dict[str, Any] | None = None,
                    keep: int = 2) -> Path:
    """Write one checkpoint atomically and keep only the ``keep`` newest ones.

    Args:
        out_dir: the run directory ``OUT``.
        model: an SB3 ``BaseAlgorithm`` (saved with its optimiser state).
        vec_normalize: the ``VecNormalize`` wrapper, or ``None``.
        args: the training arguments (JSON-serialisable).
        timesteps: SB3 timesteps done (``model.num_timesteps``).
        extra: more JSON metadata for ``meta.json``.
        keep: number of checkpoints kept (>= 1).
    """
    if keep < 1:
        raise InvalidParameterError(f"keep: must be >= 1, got {keep}")
    root = checkpoint_root(out_dir)
    final = root / f"{PREFIX}{int(timesteps):012d}"

    def writer(tmp: Path) -> None:
        model.save(tmp / MODEL_FILE)
        if vec_normalize is not None:
            vec_normalize.save(str(tmp / VECNORM_FILE))
        if hasattr(model, "replay_buffer") and getattr(model, "replay_buffer", None) is not None:
            model.save_replay_buffer(tmp / REPLAY_FILE)
        with open(tmp / RNG_FILE, "wb") as f:
            pickle.dump(rng_state(), f)
        write_json(tmp / ARGS_FILE, args)
        write_json(tmp / META_FILE, {"format": FORMAT, "timesteps": int(timesteps), **(extra or {})})

    atomic_dir(final, writer)
    _prune(root, keep)
    return final


def _prune(root: Path, keep: int) -> None:
    for p in root.glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)
    complete = list_checkpoints(root.parent)
    for p in complete[:-keep]:
        trash = root / f".tmp-del-{p.name}"
        os.replace(p, trash)
        shutil.rmtree(trash, ignore_errors=True)


def read_meta(ckpt: Path) -> dict[str, Any] | None:
    """``meta.json`` of a complete checkpoint, or ``None`` if ``ckpt`` is not one."""
    try:
        with open(ckpt / META_FILE, encoding="utf-8") as f:
            meta = json.load(f)
        if not (ckpt / MODEL_FILE).is_file() or not (ckpt / ARGS_FILE).is_file():
            return None
        if ckpt.name != f"{PREFIX}{int(meta['timesteps']):012d}":
            return None
        return dict(meta)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def list_checkpoints(out_dir: str | os.PathLike[str]) -> list[Path]:
    """The complete checkpoints of a run, oldest first."""
    root = checkpoint_root(out_dir)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX) and read_meta(p)]
    return sorted(found, key=lambda p: p.name)


def latest_checkpoint(out_dir: str | os.PathLike[str]) -> Path | None:
    """The newest complete checkpoint of a run, or ``None``."""
    found = list_checkpoints(out_dir)
    return found[-1] if found else None


def load_rng(ckpt: Path) -> None:
    """Restore the global RNG states saved in ``ckpt``."""
    path = ckpt / RNG_FILE
    if path.is_file():
        with open(path, "rb") as f:
            set_rng_state(pickle.load(f))
