"""A parser from a dataclass of arguments (one field per ``--flag``, its metadata the help text),
for the benchmark's CLIs (``consensus-tune``, ``consensus-benchmark``).

Field metadata: ``help`` (required), ``nargs`` (lists: ``"+"``/``"*"`` take several values,
without it a list repeats, ``--set A --set B``), ``positional`` (a positional argument),
``choices``. ``bool`` fields are ``--flag / --no-flag``. Flags are the field names with ``_``
written ``-``.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Sequence
from typing import Any, TypeVar

T = TypeVar("T")


def build_parser(cls: type[Any], *, prog: str, description: str = "") -> argparse.ArgumentParser:
    """The argparse parser of dataclass ``cls``."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kind = hints[f.name]
        kw: dict[str, Any] = {"help": meta.get("help", "")}
        if meta.get("choices"):
            kw["choices"] = list(meta["choices"])
        name = f.name if meta.get("positional") else "--" + f.name.replace("_", "-")
        if not meta.get("positional"):
            kw["dest"] = f.name
        if kind is bool:
            p.add_argument(name, action=argparse.BooleanOptionalAction, default=default, **kw)
        elif typing.get_origin(kind) is list:
            (item,) = typing.get_args(kind)
            if meta.get("nargs"):
                p.add_argument(name, nargs=meta["nargs"], type=item, default=default, **kw)
            else:
                p.add_argument(name, action="append", type=item, default=None, **kw)
        else:
            shown = default is not dataclasses.MISSING and default not in ("", None)
            if shown and not meta.get("positional"):
                kw["help"] += f" (default: {default})"
            if meta.get("positional"):
                p.add_argument(name, type=kind, **({"nargs": "?", "default": default}
                                                   if default is not dataclasses.MISSING else {}), **kw)
            else:
                p.add_argument(name, type=kind, default=default, **kw)
    return p


def parse(cls: type[T], argv: Sequence[str] | None, *, prog: str, description: str = "") -> T:
    """``cls`` filled from ``argv`` (``sys.argv[1:]`` if ``None``); repeatable lists default to ``[]``."""
    ns = vars(build_parser(cls, prog=prog, description=description).parse_args(argv))
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if ns.get(f.name) is None and f.default_factory is not dataclasses.MISSING:
            ns[f.name] = f.default_factory()
    return cls(**ns)
