"""Saved policies on disk: :func:`save_policy` (atomic) and :func:`load_policy` (validating, no pickle).

A saved policy is a directory holding exactly ``policy.json`` (the spec, UTF-8, sorted keys) and
``weights.npz`` (``np.savez`` of float32/float64 arrays). Loading reads the JSON with :mod:`json`
and the arrays with ``np.load(allow_pickle=False)``, refusing any ``.npz`` member that is not a
plain ``.npy`` array: nothing is unpickled and no code runs.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from consensus_env.atomic import atomic_dir
from consensus_env.errors import InvalidParameterError
from consensus_env.policies.bound import BoundPolicy
from consensus_env.policies.saved import SavedPolicy
from consensus_env.policies.spec import PolicySpec

#: ``PREFIX:PATH`` policy specs of the evaluation: the framework whose run ``PATH`` is (the
#: saved policy is the same format for all; the prefix names the ``consensus-export`` subcommand
#: that converts a run holding only framework checkpoints).
PREFIXES = ("policy", "sb3", "benchmarl", "rllib")
#: Files or folders of a framework's checkpoints (they load by unpickling).
FRAMEWORK_FILES = {"rllib": ("final_rllib", "rllib", "module"),
                   "benchmarl": ("config.pkl", "checkpoints"),
                   "sb3": ("final/model.zip", "model.zip", "checkpoints")}
#: What marks a run of each framework for a bare ``policy:PATH`` (tried in this order).
FRAMEWORK_MARKS = {"rllib": ("final_rllib", "rllib"), "benchmarl": ("config.pkl",),
                   "sb3": ("final/model.zip", "model.zip")}
POLICY_FILE = "policy.json"
WEIGHTS_FILE = "weights.npz"
#: Largest ``policy.json`` read (a spec is a few kB).
MAX_SPEC_BYTES = 1 << 20


def library_versions(*packages: str) -> dict[str, str]:
    """Versions of Python, ``consensus_env``, numpy and the installed ``packages`` (distribution
    names, e.g. ``"torch"``, ``"stable-baselines3"``), for :attr:`PolicySpec.versions`."""
    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("consensus_env", *packages):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return out


def _is_saved_policy_dir(p: Path) -> bool:
    return p.is_dir() and (p / POLICY_FILE).is_file() and (p / WEIGHTS_FILE).is_file()


def find_policy(path: str | os.PathLike[str]) -> Path | None:
    """The saved-policy directory of ``path``: ``path`` itself, or ``path/policy`` (a run
    directory), or ``None`` when neither holds ``policy.json`` and ``weights.npz``."""
    p = Path(path)
    for cand in (p, p / "policy"):
        if _is_saved_policy_dir(cand):
            return cand
    return None


def resolve_policy(spec: str) -> Path:
    """The saved-policy directory of a ``PREFIX:PATH`` spec (or a bare ``PATH``):
    :func:`find_policy` of ``PATH``.

    Raises:
        InvalidParameterError: an unknown prefix, no path, or no saved policy there; for a run that
            holds only a framework's checkpoints the message names the ``consensus-export`` command
            that converts it (those files unpickle: trusted files only).
    """
    prefix, sep, rest = spec.partition(":")
    if not sep or prefix not in PREFIXES:
        prefix, rest = "policy", spec
    if not rest:
        raise InvalidParameterError(f"policy: {prefix}: needs a path, e.g. {prefix}:models/paper-random-ppo")
    found = find_policy(rest)
    if found is not None:
        return found
    p = Path(rest)
    if not p.exists():
        raise InvalidParameterError(f"policy: {prefix}:{rest}: no such file or directory")
    framework = prefix if prefix != "policy" else next(
        (fw for fw, marks in FRAMEWORK_MARKS.items() if any((p / m).exists() for m in marks)), None)
    held = [n for n in FRAMEWORK_FILES.get(framework or "", ()) if (p / n).exists()] or (
        [p.name] if p.is_file() else [])
    if framework is not None and (held or p.suffix in (".zip", ".pt")):
        raise InvalidParameterError(
            f"policy: {prefix}:{rest} holds {framework} checkpoints ({', '.join(held) or p.name}), which "
            f"load by unpickling and are not read here; convert them once with `consensus-export {framework} "
            f"{rest}` (trusted files only), then evaluate {prefix}:{rest}")
    raise InvalidParameterError(f"policy: {prefix}:{rest}: no saved policy ({POLICY_FILE} and "
                                f"{WEIGHTS_FILE}) in it or in its policy/")


def load_saved(spec: str) -> SavedPolicy:
    """:func:`load_policy` of :func:`resolve_policy` ``(spec)``: ``"sb3:runs/x"``, ``"policy:DIR"``..."""
    return load_policy(resolve_policy(spec))


def load_bound(spec: str, env: Any, *, task: Any = None) -> BoundPolicy:
    """:func:`load_saved` ``(spec)`` bound to ``env`` (and checked against ``task``):
    :meth:`SavedPolicy.bind`."""
    return load_saved(spec).bind(env, task=task)


def save_policy(path: str | os.PathLike[str], spec: PolicySpec, weights: Mapping[str, Any]) -> Path:
    """Write the policy into directory ``path`` atomically (a temporary sibling, then a rename; an
    existing saved policy there is replaced) and return ``path``.

    Raises:
        InvalidParameterError: an invalid spec or weights (:class:`SavedPolicy`), or ``path``
            exists and is not a saved policy (nothing is overwritten then).
    """
    saved = SavedPolicy(spec, weights)
    final = Path(path)
    if final.exists() and not (final.is_dir() and set(os.listdir(final)) <= {POLICY_FILE, WEIGHTS_FILE}):
        raise InvalidParameterError(f"policy: {final} exists and is not a saved policy (only {POLICY_FILE} "
                                    f"and {WEIGHTS_FILE}); write it to a new directory, e.g. "
                                    f"{final / 'policy'}")
    text = json.dumps(saved.spec.to_json(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def writer(tmp: Path) -> None:
        (tmp / POLICY_FILE).write_text(text, encoding="utf-8")
        with open(tmp / WEIGHTS_FILE, "wb") as f:
            np.savez(f, **dict(saved.weights))  # type: ignore[arg-type]

    return atomic_dir(final, writer)


def read_spec(path: str | os.PathLike[str]) -> PolicySpec:
    """The validated :class:`PolicySpec` of a ``policy.json`` file.

    Raises:
        InvalidParameterError: one line naming the file: unreadable, not UTF-8 JSON, or not a
            valid spec.
    """
    p = Path(path)
    try:
        if p.stat().st_size > MAX_SPEC_BYTES:
            raise InvalidParameterError(f"policy: {p} is larger than {MAX_SPEC_BYTES} bytes; not a policy "
                                        f"spec")
        data = json.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise InvalidParameterError(f"policy: {p} does not exist") from None
    except OSError as exc:
        raise InvalidParameterError(f"policy: cannot read {p} ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise InvalidParameterError(f"policy: {p} is not UTF-8 text ({exc.reason} at byte "
                                    f"{exc.start})") from None
    except json.JSONDecodeError as exc:
        raise InvalidParameterError(f"policy: {p} is not valid JSON ({exc.msg} at line {exc.lineno} column "
                                    f"{exc.colno})") from None
    try:
        return PolicySpec.from_json(data)
    except InvalidParameterError as exc:
        raise InvalidParameterError(f"policy: {p}: {exc}") from None


def read_weights(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The arrays of a ``weights.npz``, read with ``allow_pickle=False``.

    Raises:
        InvalidParameterError: one line naming the file: not a zip of ``.npy`` members, an object
            (pickled) array, or a corrupted member.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidParameterError(f"policy: {p} does not exist")
    try:
        with zipfile.ZipFile(p) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise InvalidParameterError(f"policy: {p} is not an .npz archive ({exc})") from None
    odd = [n for n in names if not n.endswith(".npy")]
    if odd:
        raise InvalidParameterError(f"policy: {p} holds members that are not .npy arrays: {odd[:5]} "
                                    f"(refused)")
    out: dict[str, np.ndarray] = {}
    try:
        with np.load(p, allow_pickle=False) as z:
            for name in z.files:
                out[name] = np.asarray(z[name])
    except ValueError as exc:  # numpy's refusal of object arrays, a bad header
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InvalidParameterError(f"policy: {p}: an array is not plain numbers ({text}); refused") from None
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidParameterError(f"policy: {p} is corrupted ({type(exc).__name__}: {exc})") from None
    return out


def load_policy(path: str | os.PathLike[str]) -> SavedPolicy:
    """The :class:`SavedPolicy` in directory ``path`` (``path/policy.json``, ``path/weights.npz``),
    every field and array validated; never unpickles or imports a framework.

    Raises:
        InvalidParameterError: one line naming the file and what is wrong.
    """
    p = Path(path)
    if p.is_file() and p.name in (POLICY_FILE, WEIGHTS_FILE):
        p = p.parent
    if not p.is_dir():
        raise InvalidParameterError(f"policy: {p}: no such policy directory")
    spec = read_spec(p / POLICY_FILE)
    weights = read_weights(p / WEIGHTS_FILE)
    try:
        return SavedPolicy(spec, weights)
    except InvalidParameterError as exc:
        raise InvalidParameterError(f"policy: {p / WEIGHTS_FILE}: {exc}") from None
