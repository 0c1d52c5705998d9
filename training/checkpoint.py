"""Training checkpoints: atomic (they survive ``SIGKILL``), checksummed, and free of our own pickles.

A checkpoint is a directory ``OUT/checkpoints/ckpt_<timesteps:012d>/`` holding

==========================  ============================================================
file                        content
==========================  ============================================================
``model.zip``               the SB3 model: weights, optimiser state, ``num_timesteps``
``vecnormalize.npz``        the :class:`~stable_baselines3.common.vec_env.VecNormalize`
                            running mean / var / count of observations and returns
``replay_buffer.pkl``       off-policy algorithms only (SAC, TD3), SB3's format
``rng.json``                RNG states: python ``random``, numpy's global state, torch
``args.json``               the training arguments
``meta.json``               ``{"format": 2, "timesteps": ..., "sha256": {file: hex}, ...}``;
                            written last
==========================  ============================================================

Atomicity: everything is written into a temporary sibling directory ``.tmp-*``, each file
fsync'ed, then the directory is renamed into place with :func:`os.replace` (atomic on POSIX
within one file system) and the parent directory fsync'ed. A run killed at any instant leaves
either the complete new checkpoint or none of it; leftover ``.tmp-*`` directories are ignored
and swept by the next save. :func:`list_checkpoints` only returns directories that have a
``meta.json`` whose ``timesteps`` matches the directory name.

Integrity: ``meta.json`` holds the sha256 of every other file, computed from the files as
written and checked against a re-read before the checkpoint becomes visible; :func:`verify`
checks them again before a resume (a truncated or bit-flipped file, garbage state, a bad
``meta.json`` are found there), and the trainer falls back to the newest intact checkpoint.

Untrusted files: our own state is JSON and ``.npz`` (loaded with ``allow_pickle=False``).
``model.zip`` and ``replay_buffer.pkl`` are SB3's formats, which unpickle when loaded and so
can run code: resume only runs you trust.
"""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.atomic import atomic_dir
from consensus_env.errors import ConsensusEnvError, InvalidParameterError
from training.args import read_json
from training.files import write_json

FORMAT = 2
PREFIX = "ckpt_"
MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.npz"
REPLAY_FILE = "replay_buffer.pkl"
RNG_FILE = "rng.json"
ARGS_FILE = "args.json"
META_FILE = "meta.json"
#: The trusted bundle of a finished SB3 run (``OUT/final``) and of an RLlib run (``OUT/final_rllib``).
FINAL_DIR = "final"
RLLIB_FINAL_DIR = "final_rllib"
#: The saved policy of a finished run (:mod:`consensus_env.policies`: safe to load and share).
POLICY_DIR = "policy"
#: The running statistics of a VecNormalize, as saved in :data:`VECNORM_FILE`.
VECNORM_KEYS = ("obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count")


class CheckpointError(ConsensusEnvError, ValueError):
    """A checkpoint that is incomplete or damaged; the message says which file and how."""


def checkpoint_root(out_dir: str | os.PathLike[str]) -> Path:
    """``OUT/checkpoints``."""
    return Path(out_dir) / "checkpoints"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------- state as JSON / npz
def rng_state() -> dict[str, Any]:
    """The global RNG states SB3 draws from (python ``random``, numpy, torch), as JSON values."""
    import torch

    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (SB3 draws from it)
    return {"python": {"version": version, "state": list(internal), "gauss": gauss},
            "numpy": {"kind": str(kind), "keys": np.asarray(keys).tolist(), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
            "torch": torch.get_rng_state().tolist()}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` saved.

    Raises:
        CheckpointError: ``state`` is not what :func:`rng_state` writes.
    """
    import torch

    try:
        py, npy = state["python"], state["numpy"]
        internal = tuple(int(v) for v in py["state"])
        keys = np.asarray(npy["keys"], dtype=np.int64)
        torch_state = torch.tensor(state["torch"], dtype=torch.uint8)
        if len(internal) != 625 or keys.shape != (624,) or npy["kind"] != "MT19937":
            raise ValueError("wrong sizes")
        if keys.min() < 0 or keys.max() >= 2**32 or torch_state.ndim != 1:
            raise ValueError("values out of range")
        gauss = None if py["gauss"] is None else float(py["gauss"])
        random.setstate((int(py["version"]), internal, gauss))
        np.random.set_state(("MT19937", keys.astype(np.uint32), int(npy["pos"]),  # noqa: NPY002
                             int(npy["has_gauss"]), float(npy["cached_gaussian"])))
        torch.set_rng_state(torch_state)
    except (KeyError, TypeError, ValueError, RuntimeError, OverflowError) as exc:
        raise CheckpointError(f"{RNG_FILE}: not an RNG state ({type(exc).__name__}: {exc})") from None


def save_vec_normalize(vn: Any, path: Path) -> None:
    """VecNormalize's running statistics as ``.npz`` (no pickle)."""
    with open(path, "wb") as f:
        np.savez(f, obs_mean=vn.obs_rms.mean, obs_var=vn.obs_rms.var, obs_count=vn.obs_rms.count,
                 ret_mean=vn.ret_rms.mean, ret_var=vn.ret_rms.var, ret_count=vn.ret_rms.count)


def load_vec_normalize(vn: Any, path: Path) -> None:
    """Restore :func:`save_vec_normalize`'s statistics into the fresh VecNormalize ``vn``.

    Raises:
        CheckpointError: not such a file, or statistics of another shape.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            got = {k: np.asarray(z[k], dtype=np.float64) for k in VECNORM_KEYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{VECNORM_FILE}: not VecNormalize statistics ({exc})") from None
    for prefix, rms in (("obs", vn.obs_rms), ("ret", vn.ret_rms)):
        mean, var, count = got[f"{prefix}_mean"], got[f"{prefix}_var"], got[f"{prefix}_count"]
        if mean.shape != np.shape(rms.mean) or var.shape != np.shape(rms.var) or count.shape != ():
            raise CheckpointError(f"{VECNORM_FILE}: {prefix} statistics of shape {mean.shape}, the env's are "
                                  f"{np.shape(rms.mean)}")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var >= 0).all() and count > 0):
            raise CheckpointError(f"{VECNORM_FILE}: {prefix} statistics are not finite and positive")
        rms.mean, rms.var, rms.count = mean, var, float(count)


# ---------------------------------------------------------------------------- writing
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
            save_vec_normalize(vec_normalize, tmp / VECNORM_FILE)
        if hasattr(model, "replay_buffer") and getattr(model, "replay_buffer", None) is not None:
            model.save_replay_buffer(tmp / REPLAY_FILE)
        write_json(tmp / RNG_FILE, rng_state())
        write_json(tmp / ARGS_FILE, args)
        digests = {p.name: sha256(p) for p in sorted(tmp.iterdir()) if p.is_file()}
        write_json(tmp / META_FILE, {"format": FORMAT, "timesteps": int(timesteps), "sha256": digests,
                                     **(extra or {})})
        problem = _check_files(tmp, digests)  # what is on disk is what was checksummed
        if problem:
            raise CheckpointError(f"checkpoint {final.name} failed its check as written: {problem}")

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
    """``meta.json`` of a complete checkpoint (its ``timesteps`` matching the name, its files
    present), or ``None`` if ``ckpt`` is not one. Checksums are :func:`verify`'s job."""
    try:
        meta = read_json(ckpt / META_FILE, META_FILE)
        if not isinstance(meta, dict) or ckpt.name != f"{PREFIX}{int(meta['timesteps']):012d}":
            return None
        needed = [MODEL_FILE, ARGS_FILE, *meta.get("sha256", {})]
        if not all((ckpt / name).is_file() for name in needed):
            return None
        return dict(meta)
    except (InvalidParameterError, KeyError, TypeError, ValueError, OverflowError, AttributeError):
        return None


def _check_files(ckpt: Path, digests: Any) -> str:
    """Empty if every file of ``digests`` is in ``ckpt`` with that sha256, else what is wrong."""
    if not isinstance(digests, dict) or not digests:
        return "meta.json lists no checksums"
    for name, want in digests.items():
        path = ckpt / str(name)
        if os.sep in str(name) or not path.is_file():
            return f"{name} is missing"
        if sha256(path) != want:
            return f"{name} does not match its checksum (truncated or modified)"
    return ""


def verify(ckpt: Path) -> dict[str, Any]:
    """``meta.json`` of an intact checkpoint: format 2, every file present with its checksum.

    Raises:
        CheckpointError: the first problem found (one line).
    """
    meta = read_meta(ckpt)
    if meta is None:
        raise CheckpointError(f"{ckpt.name}: {META_FILE} is missing or damaged")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{ckpt.name}: format {meta.get('format')!r}, not {FORMAT} (older checkpoints "
                              f"hold pickled state, which is not loaded)")
    problem = _check_files(ckpt, meta.get("sha256"))
    if problem:
        raise CheckpointError(f"{ckpt.name}: {problem}")
    for name in (MODEL_FILE, ARGS_FILE, RNG_FILE):
        if name not in meta["sha256"]:
            raise CheckpointError(f"{ckpt.name}: {name} is missing")
    return meta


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


def newest_first(out_dir: str | os.PathLike[str]) -> Iterator[Path]:
    """Every ``ckpt_*`` directory of a run, newest first (complete or not: a resume tries each)."""
    root = checkpoint_root(out_dir)
    if root.is_dir():
        yield from sorted((p for p in root.iterdir() if p.is_dir() and p.name.startswith(PREFIX)),
                          key=lambda p: p.name, reverse=True)


def load_rng(ckpt: Path) -> None:
    """Restore the global RNG states saved in ``ckpt``."""
    set_rng_state(read_json(ckpt / RNG_FILE, RNG_FILE))
