"""The machinery of every command's arguments: one dataclass per command, declared beside it,
whose field metadata is the ``--help`` text.

:func:`option` declares a field (its help, and how it is spelled on the command line when the
type alone does not say it); :func:`build_parser` turns any such dataclass into an argparse
parser and :func:`parse` into an instance (a plain ``dataclasses.field(metadata={"help": ...})``
works too: every other key is optional). Flags are the field names with ``_`` written ``-``;
``bool`` fields are ``--flag / --no-flag``; ``list`` fields repeat (``--set A --set B``) or take
several values (``nargs``). A command is its dataclass and a body run by
:func:`training.cli.main`. Every ``--help`` ends with how torch's threads are chosen
(:data:`training.threads.HELP_NOTE`).

The values the commands share: Python literals (:func:`parse_literal`, ``--set KEY=VALUE``),
seeds, finite numbers, torch devices, JSON files of ours read back (:func:`read_json`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from consensus_env.errors import InvalidParameterError
from training.threads import HELP_NOTE

T = TypeVar("T")

#: Nesting depth refused in JSON files read back (``args.json``, ``policy.json``, ``meta.json``).
MAX_JSON_DEPTH = 64
#: The largest seed numpy's ``default_rng`` and torch both accept (``2**63 - 1``).
MAX_SEED = 2**63 - 1


# ---------------------------------------------------------------------------- the machinery
def option(help: str | Callable[[], str], default: Any = dataclasses.MISSING, *,
           factory: Callable[[], Any] | None = None, metavar: str | None = None,
           choices: Sequence[str] | None = None, nargs: str | None = None, positional: bool = False,
           flag: str | None = None, convert: Callable[[str], Any] | None = None,
           group: str | None = None, show_default: bool = True) -> Any:
    """A dataclass field of a CLI: ``help`` (a string, or a function giving one) is its
    ``--help`` text; the keywords spell what the type does not say (see :func:`build_parser`)."""
    meta = {"help": help, "metavar": metavar, "choices": choices, "nargs": nargs, "positional": positional,
            "flag": flag, "convert": convert, "group": group, "show_default": show_default}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _base_type(hint: Any) -> tuple[Any, bool]:
    """``(type, optional)`` of a field annotation (``X | None`` -> ``(X, True)``)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return rest[0], True
    return hint, False


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _number(kind: type) -> Callable[[str], Any]:
    def convert(text: str) -> Any:
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None

    convert.__name__ = kind.__name__
    return convert


def build_parser(cls: type, prog: str, description: str | None = None, *,
                 defaults: bool = True) -> argparse.ArgumentParser:
    """The parser of dataclass ``cls`` (fields declared with :func:`option`). ``defaults=False``:
    absent flags are left out of the namespace (to tell which ones were given)."""
    p = argparse.ArgumentParser(prog=prog, description=description, epilog=HELP_NOTE,
                                argument_default=None if defaults else argparse.SUPPRESS)
    hints = typing.get_type_hints(cls)
    groups: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        md = f.metadata
        if "help" not in md:
            continue
        help_ = md["help"]() if callable(md["help"]) else md["help"]
        typ, _ = _base_type(hints[f.name])
        origin = typing.get_origin(typ)
        default = _default(f)
        kw: dict[str, Any] = {}
        if defaults:
            kw["default"] = default
        if md.get("metavar"):
            kw["metavar"] = md.get("metavar")
        if md.get("choices"):
            kw["choices"] = list(md["choices"])
        target: Any = p
        group = md.get("group")
        if group:
            if group not in groups:
                groups[group] = p.add_mutually_exclusive_group()
            target = groups[group]
        if md.get("positional"):
            target.add_argument(f.name, help=help_, nargs="?" if default is not dataclasses.MISSING else None,
                                **kw)
            continue
        name = md.get("flag") or "--" + f.name.replace("_", "-")
        kw["dest"] = f.name
        shown = md.get("show_default", True) and default not in (None, "", [], ())
        if typ is bool:
            target.add_argument(name, action=argparse.BooleanOptionalAction,
                                help=help_ + (f" (default: {'on' if default else 'off'})" if shown else ""),
                                **kw)
            continue
        if origin is list:
            (item,) = typing.get_args(typ)
            conv = md.get("convert") or (_number(item) if item in (int, float) else str)
            if md.get("nargs"):
                kw["nargs"] = md.get("nargs")
                text = help_ + (f" (default: {' '.join(map(str, default))})" if shown else "")
            else:
                kw["action"] = "append"
                text = help_ + " [repeatable]"
            target.add_argument(name, type=conv, help=text, **kw)
            continue
        conv = md.get("convert") or (_number(typ) if typ in (int, float) else str)
        shown_default = ",".join(map(str, default)) if isinstance(default, tuple) else default
        target.add_argument(name, type=conv, help=help_ + (f" (default: {shown_default})" if shown else ""),
                            **kw)
    return p


def parse(cls: type[T], argv: Sequence[str] | None, prog: str, description: str | None = None) -> T:
    """``cls`` from the command line ``argv`` (``sys.argv[1:]`` when ``None``)."""
    ns = build_parser(cls, prog, description).parse_args(None if argv is None else list(argv))
    return cls(**vars(ns))


def to_argv(obj: Any, *, skip: Sequence[str] = ()) -> list[str]:
    """The flags that rebuild ``obj`` with :func:`parse` (fields different from the defaults)."""
    parts: list[str] = []
    defaults = type(obj)()
    for f in dataclasses.fields(obj):
        if f.name in skip or "help" not in f.metadata:
            continue
        v, d = getattr(obj, f.name), getattr(defaults, f.name)
        if v == d:
            continue
        flag = f.metadata.get("flag") or "--" + f.name.replace("_", "-")
        if isinstance(v, bool):
            parts.append(flag if v else "--no-" + flag[2:])
        elif isinstance(v, list):
            for item in v:
                parts += [flag, str(item)]
        else:
            parts += [flag, str(v)]
    return parts


def comma_list(choices: Sequence[str]) -> Callable[[str], tuple[str, ...]]:
    """An argparse converter: ``"a,b"`` -> ``("a", "b")``, each one of ``choices``."""
    def convert(text: str) -> tuple[str, ...]:
        items = tuple(s.strip() for s in text.split(",") if s.strip())
        bad = [s for s in items if s not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"unknown {bad or text!r}; choose from {list(choices)}")
        return items

    return convert


# ---------------------------------------------------------------------------- values
def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def flag(name: str) -> str:
    """The command-line flag of field ``name`` (``report_seeds`` -> ``--report-seeds``)."""
    return "--" + name.replace("_", "-")


def json_depth(obj: Any, limit: int = MAX_JSON_DEPTH) -> int:
    """Nesting depth of a parsed JSON value, counted without recursion; stops past ``limit``."""
    depth, stack = 0, [(obj, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (dict, list)):
            depth = max(depth, d)
            if depth > limit:
                return depth
            stack.extend((v, d + 1) for v in (node.values() if isinstance(node, dict) else node))
    return depth


def read_json(path: Path, what: str) -> Any:
    """A JSON file of ours read back: a one-line :class:`InvalidParameterError` when it is missing,
    not JSON, or nested deeper than :data:`MAX_JSON_DEPTH`."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidParameterError(f"{what}: cannot read {path} ({exc})") from None
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise InvalidParameterError(f"{what}: {path} is not valid JSON ({first_line(exc)})") from None
    if json_depth(obj) > MAX_JSON_DEPTH:
        raise InvalidParameterError(f"{what}: {path} is nested more than {MAX_JSON_DEPTH} levels deep")
    return obj


def parse_literal(name: str, text: str) -> Any:
    """A Python literal (``ast.literal_eval``); a bare word such as ``erdos-renyi`` is a string.

    Raises:
        InvalidParameterError: not a literal, nested too deeply, a dict or set with unhashable
            members (``{[1]: 2}``), or a number that overflows float64 (``1e999`` reads as ``inf``)
            anywhere in it.
    """
    if len(text) > 100_000:
        raise InvalidParameterError(f"{name}: value of {len(text)} characters; at most 100000")
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        if text and all(c.isalnum() or c in "-_." for c in text) and not text[0].isdigit():
            return text
        raise InvalidParameterError(
            f"{name}: cannot parse {text!r} as a Python literal (number, tuple, list, dict, quoted string)"
        ) from None
    except TypeError:  # {[1]: 2}, {[1]}: an unhashable key or member
        raise InvalidParameterError(f"{name}: {text!r} has an unhashable dict key or set member") from None
    except (RecursionError, MemoryError):
        raise InvalidParameterError(f"{name}: {text[:40]!r}... is nested too deeply") from None
    if not _all_finite(value):
        raise InvalidParameterError(f"{name}: {text[:40]!r} holds a number beyond float64's range (it reads "
                                    "as inf); every number must be finite (|x| <= 1.8e+308)")
    return value


def _all_finite(value: Any) -> bool:
    """Whether every float and complex number in a literal (through tuples, lists, sets and dict
    keys and values) is finite; iterative, so any depth ``ast.literal_eval`` returned is walked."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, float):
            if not math.isfinite(v):
                return False
        elif isinstance(v, complex):
            if not (math.isfinite(v.real) and math.isfinite(v.imag)):
                return False
        elif isinstance(v, dict):
            stack.extend(v.keys())
            stack.extend(v.values())
        elif isinstance(v, (list, tuple, set, frozenset)):
            stack.extend(v)
    return True


def parse_overrides(items: Sequence[str], flag: str = "--set") -> dict[str, Any]:
    """``["KEY=VALUE", ...]`` -> ``{KEY: literal}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InvalidParameterError(f"{flag}: expected KEY=VALUE, got {item!r}")
        out[key] = parse_literal(f"{flag} {key}", value.strip())
    return out


def check_seed(flag: str, seed: Any) -> None:
    """Raise unless ``seed`` is an int in ``[0, MAX_SEED]``."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise InvalidParameterError(f"{flag}: must be an integer in [0, 2**63 - 1], got {seed!r}")


def check_finite(flag: str, value: float, *, low: float | None = None, low_open: bool = False,
                 high: float | None = None) -> None:
    """Raise unless ``value`` is finite and within the bounds (``low < value`` with ``low_open``)."""
    ok = isinstance(value, (int, float)) and math.isfinite(value)
    if ok and low is not None:
        ok = value > low if low_open else value >= low
    if ok and high is not None:
        ok = value <= high
    if not ok:
        lo = "" if low is None else f" {'>' if low_open else '>='} {low:g}"
        hi = "" if high is None else f"{' and' if lo else ''} <= {high:g}"
        raise InvalidParameterError(f"{flag}: must be a finite number{lo}{hi}, got {value!r}")


def check_device(flag: str, device: str) -> None:
    """Raise unless ``device`` names a torch device (``cpu``, ``cuda``, ``cuda:1``, ``mps``, ``auto``)."""
    kind, _, index = device.partition(":")
    known = ("auto", "cpu", "cuda", "mps", "xpu", "meta")
    if kind not in known or (index and not index.isdigit()) or (kind == "auto" and index):
        raise InvalidParameterError(f"{flag}: must be a torch device (auto, cpu, cuda, cuda:N, mps), "
                                    f"got {device!r}")


def check_counts(args: Any, names: Sequence[str], low: int = 1) -> None:
    """Raise unless every field ``names`` of ``args`` is an int ``>= low`` (``None`` passes: a default)."""
    for name in names:
        value = getattr(args, name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < low):
            raise InvalidParameterError(f"{flag(name)}: must be >= {low}, got {value!r}")


def dataclass_from_json(cls: type[T], obj: Any, what: str) -> T:
    """``cls`` (a dataclass of :func:`option` fields) from a saved JSON object (missing fields take
    their defaults); every value must have its field's type, so a hand-edited file fails here with
    the field's name."""
    if not isinstance(obj, dict):
        raise InvalidParameterError(f"{what}: not a JSON object of {cls.__name__} fields")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(obj) - names)
    if unknown:
        raise InvalidParameterError(f"{what}: unknown fields {unknown[:5]}")
    out = cls(**obj)
    hints = typing.get_type_hints(cls)
    for name in names:
        if not _has_type(getattr(out, name), hints[name]):
            typ = getattr(hints[name], "__name__", "a list of strings")
            raise InvalidParameterError(f"{what}: {name} must be {typ}, got {getattr(out, name)!r}")
    return out


def _has_type(value: Any, typ: Any) -> bool:
    base, optional = _base_type(typ)
    if optional and value is None:
        return True
    if typing.get_origin(base) is list:
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if base is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if base is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, base)
