"""The arguments of every CLI: one dataclass each, whose field metadata is the ``--help`` text.

:func:`option` declares a field (its help, and how it is spelled on the command line when the
type alone does not say it); :func:`build_parser` turns any such dataclass into an argparse
parser and :func:`parse` into an instance (a plain ``dataclasses.field(metadata={"help": ...})``
works too: every other key is optional). Flags are the field names with ``_`` written ``-``;
``bool`` fields are ``--flag / --no-flag``; ``list`` fields repeat (``--set A --set B``) or take
several values (``nargs``). Adding a CLI is one dataclass here and ``parse(ThatArgs, argv)``.

=======================  ================================================  ===================================
dataclass                command                                           run by
=======================  ================================================  ===================================
:class:`EvalArgs`        ``consensus-eval``                                :mod:`training.evaluation.evaluate`
:class:`TrainArgs`       ``consensus-train`` (SB3 and RLlib)               :mod:`training.train`
:class:`BenchArgs`       ``consensus-bench``                               :mod:`training.perf.bench`
:class:`SoakArgs`        ``python -m training.perf.soak``                  :mod:`training.perf.soak`
:class:`ThroughputArgs`  ``python -m training.perf.throughput``            :mod:`training.perf.throughput`
:class:`ReportArgs`      ``python -m training.evaluation.report``          :mod:`training.evaluation.report`
:class:`FiguresArgs`     ``python -m training.evaluation.beyond_figures``
:class:`TasksArgs`       ``python -m training.tasks``                      :mod:`training.tasks`
=======================  ================================================  ===================================
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import shlex
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from consensus_env.errors import InvalidParameterError
from consensus_env.scenarios import Scenario, list_scenarios, make_scenario
from consensus_env.suites import SIDES
from training.cli import first_line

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
    p = argparse.ArgumentParser(prog=prog, description=description,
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


# ---------------------------------------------------------------------------- consensus-eval
PAPER_SCENARIOS: tuple[str, ...] = ("paper-a", "paper-b", "paper-c", "paper-d")
DEFAULT_POLICIES: tuple[str, ...] = ("zero", "adaptive", "oracle")
TRUST_NOTE = ("sb3:PATH loads an SB3 model zip, which can run code when loaded (pickle): load only "
              "files you trust")


@dataclass
class EvalArgs:
    """``consensus-eval``: every policy, classical or learned, through one evaluation path."""

    scenario: list[str] = option(
        lambda: f"scenarios (default: the four paper cases); known: {', '.join(list_scenarios())}",
        factory=lambda: list(PAPER_SCENARIOS), nargs="+", metavar="NAME", show_default=False)
    policy: list[str] = option(
        "zero, fixed-gain, consensus, adaptive, oracle, or PREFIX:ARG (sb3:PATH, rllib:PATH); "
        + TRUST_NOTE, factory=lambda: list(DEFAULT_POLICIES), nargs="+", metavar="NAME")
    seeds: int = option("paired seeds per (scenario, policy)", 1, metavar="N")
    seed: int = option("first seed; the seeds are seed .. seed + seeds - 1", 0, metavar="S")
    horizon: float = option("episode length in seconds", 20.0, metavar="T")
    dt: float = option("control step in seconds", 0.01)
    set: list[str] = option("scenario override KEY=VALUE; VALUE is a Python literal (a bare word is a "
                            "string)", factory=list, metavar="KEY=VALUE")
    k: str | None = option("gains of adaptive / fixed-gain: a number or a tuple like 5,5,0 (default: "
                           "Remark 5 on the paper scenarios, else 5)", None)
    gamma: str = option("adaptive learning rate(s): a number or a tuple", "5.0")
    eps: float = option("time-to-consensus band: max_i |x_i - mean(x0)| <= eps", 0.01)
    method: str = option("core integration method: auto, exact, rk4", "auto")
    json: str | None = option("write the results as JSON to this path", None, metavar="PATH")
    csv: str | None = option("write the per-run results as CSV to this path", None, metavar="PATH")
    plot: str | None = option("write paper-style PNG figures into this folder", None, metavar="DIR")
    progress: bool = option("show a progress bar on a terminal", True)
    suite: str | None = option("evaluate a generalisation split instead of --scenario "
                               "(list: python -m consensus_env.suites)", None, metavar="NAME")
    side: str = option("side of the --suite split", "both", choices=SIDES)
    task: str | None = option("a benchmark task (consensus-benchmark list) instead of --scenario: its test "
                              "seeds, primary metric J, normalised score S and secondary columns; policies "
                              "also adaptive-tuned and fixed-gain-tuned", None, metavar="NAME")
    test_seeds: int = option("with --task: test seeds scored (0: all of the task's)", 0, metavar="N")
    symmetry: bool = option("with --task: also the symmetry split (x0 negated, shifted, scaled 10x)", False)


# ---------------------------------------------------------------------------- consensus-train
ALGOS = ("ppo", "sac", "td3", "recurrent-ppo")
FRAMEWORKS = ("sb3", "rllib")
RESUME_NOTE = ("--resume loads the run's SB3 model zip files, which can run code when loaded (pickle): "
               "resume only runs you trust")


def _check_device(flag: str, device: str) -> None:
    """Raise unless ``device`` names a torch device (``cpu``, ``cuda``, ``cuda:1``, ``mps``, ``auto``)."""
    kind, _, index = device.partition(":")
    known = ("auto", "cpu", "cuda", "mps", "xpu", "meta")
    if kind not in known or (index and not index.isdigit()) or (kind == "auto" and index):
        raise InvalidParameterError(f"{flag}: must be a torch device (auto, cpu, cuda, cuda:N, mps), "
                                    f"got {device!r}")


@dataclass
class TrainArgs:
    """``consensus-train``: learned policies on the consensus benchmark, compared with the adaptive
    controller."""

    algo: str = option("ppo | sac | td3 | recurrent-ppo (sb3-contrib)", "ppo")
    scenario: str = option("training scenario (consensus_env.list_scenarios())", "constant")
    set: list[str] = option("scenario override KEY=VALUE, as consensus-eval --set", factory=list,
                            metavar="VALUE")
    dt: float = option("control step in seconds", 0.05)
    max_cycles: int = option("steps per training episode", 200)
    task: str = option("a benchmark task of training.tasks: its command, then these flags", "")
    suite: str = option("train on the train side of a generalisation split (consensus_env.suites): its "
                        "scenario and overrides, --max-degree its maximum degree; the report's held-out "
                        "split is its test side", "")
    timesteps: int = option("SB3 timesteps (agent-steps; env-steps with --centralized)", 200_000)
    num_envs: int = option("parallel environments B (rows = B * n with parameter sharing)", 8)
    seed: int = option("seed of the networks, the environments and the action noise", 0)
    device: str = option("torch device: auto, cpu, cuda, cuda:N, mps", "cpu")
    threads: int = option("torch CPU threads (0 = torch's default)", 1)
    centralized: bool = option("one policy for all agents on the Gymnasium vector env", False)
    prev_action: bool = option("observe the agent's previous action", False)
    time_feature: bool = option("observe t / T", False)
    history: int = option("stack the last K observation frames (VecFrameStack)", 1)
    max_degree: int = option("pad neighbour slots to D (0 = the training graph's maximum degree)", 0)
    normalize: bool = option("VecNormalize observations and rewards", True)
    reward_floor: float = option("training reward max(r, -F), and -F per remaining step on divergence "
                                 "(0 = off); see training.vec.make_reward_floor", 0.0)
    train_divergence_bound: float = option("end training episodes when |x| exceeds this (0 = the "
                                           "scenario's bound); evaluation keeps the scenario's", 0.0)
    net_arch: str = option("hidden layer sizes, comma separated", "64,64")
    learning_rate: float = option("Adam learning rate", 0.0003)
    gamma: float = option("discount factor per step", 0.99)
    n_steps: int = option("PPO rollout steps per row", 128)
    batch_size: int = option("minibatch size (0 = the algorithm's default / one rollout in 8)", 0)
    n_epochs: int = option("PPO epochs per rollout", 10)
    ent_coef: float = option("PPO entropy coefficient", 0.0)
    buffer_size: int = option("SAC/TD3 replay buffer size", 200_000)
    out: str = option("run directory (default runs/<scenario>-<algo>-s<seed>)", "")
    resume: str = option("continue the run in this directory from its newest intact checkpoint; "
                         + RESUME_NOTE, "")
    checkpoint_every: int = option("timesteps between checkpoints (0 = timesteps / 5)", 0)
    keep_checkpoints: int = option("complete checkpoints kept", 2)
    eval_every: int = option("timesteps between evaluations (0 = timesteps / 5, -1 = never)", 0)
    eval_seeds: int = option("fixed evaluation seeds (paired with the adaptive controller)", 8)
    progress_bar: bool = option("show a progress bar", True)
    tensorboard: bool = option("write TensorBoard logs to OUT/tb", True)
    verbose: int = option("SB3 verbosity", 0)
    report: bool = option("write OUT/report.json and OUT/report.md", True)
    report_seeds: int = option("paired seeds of the final report", 20)
    report_seed_offset: int = option("first seed of the report and eval (disjoint from training draws)",
                                     100_000)
    heldout_scenario: list[str] = option("held-out scenario (default: the --suite split's test side, "
                                         "else the training scenario)", factory=list, metavar="VALUE")
    heldout_set: list[str] = option("held-out override KEY=VALUE (default: the --suite split's test "
                                    "side, else 2x the agents and wider coefficient ranges)", factory=list,
                                    metavar="VALUE")
    framework: str = option("sb3 | rllib (multi-agent PPO over the PettingZoo env)", "sb3")
    ray_address: str = option("Ray cluster address for --framework rllib (default: local Ray)", "")

    def validate(self) -> None:
        """Raise :class:`InvalidParameterError` naming the first bad argument."""
        if self.algo not in ALGOS:
            raise InvalidParameterError(f"--algo: must be one of {list(ALGOS)}, got {self.algo!r}")
        if self.framework not in FRAMEWORKS:
            raise InvalidParameterError(f"--framework: must be one of {list(FRAMEWORKS)}, "
                                        f"got {self.framework!r}")
        for name in ("timesteps", "num_envs", "max_cycles", "history", "n_steps", "n_epochs", "eval_seeds",
                     "report_seeds", "keep_checkpoints", "buffer_size"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 1, got {getattr(self, name)}")
        for name in ("max_degree", "threads", "checkpoint_every", "batch_size", "report_seed_offset"):
            if getattr(self, name) < 0:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 0, got {getattr(self, name)}")
        check_seed("--seed", self.seed)
        check_seed("--report-seed-offset", self.report_seed_offset + self.report_seeds + self.eval_seeds)
        check_finite("--reward-floor", self.reward_floor, low=0.0)
        check_finite("--train-divergence-bound", self.train_divergence_bound, low=0.0)
        check_finite("--dt", self.dt, low=0.0, low_open=True)
        check_finite("--gamma", self.gamma, low=0.0, low_open=True, high=1.0)
        check_finite("--learning-rate", self.learning_rate, low=0.0, low_open=True)
        check_finite("--ent-coef", self.ent_coef, low=0.0)
        _check_device("--device", self.device)
        if self.centralized and self.max_degree:
            raise InvalidParameterError("--max-degree: only with parameter sharing (not --centralized)")
        self.hidden_layers()

    def hidden_layers(self) -> list[int]:
        try:
            sizes = [int(s) for s in self.net_arch.split(",") if s.strip()]
        except ValueError:
            sizes = []
        if not sizes or min(sizes) < 1 or max(sizes) > 1 << 16:
            raise InvalidParameterError(f"--net-arch: must be comma-separated ints in [1, 65536], "
                                        f"got {self.net_arch!r}")
        return sizes

    @property
    def out_dir(self) -> Path:
        return Path(self.out or f"runs/{self.scenario}-{self.algo}-s{self.seed}")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _flag(name: str) -> str:
    return name.replace("_", "-")


TRAIN_DESCRIPTION = ("Train learned policies on the consensus benchmark and report them against the "
                     "adaptive controller. " + RESUME_NOTE + ".")


def train_args_from_json(obj: Any, what: str) -> TrainArgs:
    """:class:`TrainArgs` from a saved ``args.json`` (missing fields take their defaults); every
    value must have its field's type (a hand-edited file fails here, with the flag's name)."""
    if not isinstance(obj, dict):
        raise InvalidParameterError(f"{what}: not the args.json of a consensus-train run")
    fields = {f.name for f in dataclasses.fields(TrainArgs)}
    unknown = sorted(set(obj) - fields)
    if unknown:
        raise InvalidParameterError(f"{what}: args.json has unknown fields {unknown[:5]}")
    args = TrainArgs(**obj)
    hints = typing.get_type_hints(TrainArgs)
    for name in fields:
        if not _has_type(getattr(args, name), hints[name]):
            typ = getattr(hints[name], "__name__", "a list of strings")
            raise InvalidParameterError(f"{what}: args.json: {name} must be {typ}, "
                                        f"got {getattr(args, name)!r}")
    return args


def _has_type(value: Any, typ: Any) -> bool:
    if typing.get_origin(typ) is list:
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    if typ is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if typ is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, typ)


def command_line(args: TrainArgs) -> str:
    """A ``consensus-train`` command reproducing ``args`` (non-default flags only)."""
    return "consensus-train " + shlex.join(to_argv(args, skip=("resume", "task", "suite")))


def train_scenario(args: TrainArgs) -> Scenario:
    """The training :class:`Scenario` (``--scenario`` with ``--set``)."""
    return make_scenario(args.scenario, **parse_overrides(args.set))


# ---------------------------------------------------------------------------- consensus-bench
#: Every section of ``consensus-bench``, in the order they run; ``training`` (it trains, and needs
#: the ``benchmarl`` extra) runs only when asked for: it is not in :data:`DEFAULT_BENCH_SECTIONS`.
BENCH_SECTIONS = ("parallel", "sb3", "vector", "core", "adaptive", "torch", "training")
DEFAULT_BENCH_SECTIONS = tuple(s for s in BENCH_SECTIONS if s != "training")


@dataclass
class BenchArgs:
    """``consensus-bench``: agent-steps per second of every hot path, the alternatives in the same run."""

    quick: bool = option("short timings, SuperSuit at B=1024 skipped (under a minute)", False, group="mode")
    smoke: bool = option("tiny sizes, for tests (seconds)", False, group="mode")
    json: str | None = option("also write the results as JSON", None, metavar="PATH")
    seconds: float | None = option("time budget per figure (default 1.5; quick 0.3; smoke 0.05)", None)
    repeats: int = option("timed runs per figure; the best counts", 3)
    sections: tuple[str, ...] = option(
        f"comma-separated subset of {', '.join(BENCH_SECTIONS)} (training: opt-in, it trains for minutes "
        "and needs the benchmarl extra)", DEFAULT_BENCH_SECTIONS, convert=comma_list(BENCH_SECTIONS),
        metavar="LIST")
    training_repeats: int = option("runs of each learner of the training section, in turn; the median "
                                   "rate counts", 1, metavar="R")
    compare: bool | None = option(
        "MPE2 and SuperSuit beside ours: by default where installed (a 'skipped: reason' row "
        "otherwise); --compare: required, exit status 1 when one cannot run; --no-compare: skip them",
        None, show_default=False)
    targets: bool = option("print the levels each figure is measured against", False)
    seed: int = option("seed of the scenarios and actions", 0)

    def validate(self) -> None:
        for name in ("repeats", "training_repeats"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 1, got {getattr(self, name)}")
        if self.seconds is not None:
            check_finite("--seconds", self.seconds, low=0.0, low_open=True, high=3600.0)
        check_seed("--seed", self.seed)


# ---------------------------------------------------------------------------- training throughput
#: The learners of :mod:`training.perf.throughput`, in the order they run.
THROUGHPUT_LEARNERS = ("bound", "native-mappo", "native-ippo", "native-mappo-sb3ppo", "native-ippo-sb3ppo",
                       "sb3-ppo", "sb3-ppo-64", "generic-mappo", "native-ppo")


@dataclass
class ThroughputArgs:
    """Training throughput: agent-steps per second of end-to-end learning, beside the learner's bound."""

    quick: bool = option("a seconds-long smoke run (figures without meaning)", False)
    repeats: int = option("runs of each learner, in turn; the median rate counts", 1, metavar="R")
    learners: list[str] = option("learners to run", factory=lambda: list(THROUGHPUT_LEARNERS), nargs="+",
                                 choices=THROUGHPUT_LEARNERS, metavar="NAME")
    task: str = option("a task of consensus_env.benchmarl (python -m consensus_env.benchmarl --help)",
                       "time-varying")
    num_envs: int | None = option("episodes collected together (default 200; quick 8)", None, metavar="B")
    iterations: int | None = option("collection + update iterations of every learner (default 10, the "
                                    "slow ones 1; quick 1)", None, metavar="N")
    rollout_steps: int | None = option("steps per env per iteration (default 30; quick 10)", None,
                                       metavar="T")
    minibatch: int | None = option("agent-samples per minibatch (default 12000; quick 400)", None,
                                   metavar="M")
    epochs: int | None = option("passes over each sample (default 10; quick 2)", None, metavar="K")
    threads: int = option("torch intra-op threads of every learner", 1)
    seed: int = option("seed of every learner (torch, the env rows)", 0)
    json: str | None = option("also write the report as JSON", None, metavar="PATH")

    def validate(self) -> None:
        for name in ("repeats", "threads", "num_envs", "iterations", "rollout_steps", "minibatch", "epochs"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 1, got {value}")
        check_seed("--seed", self.seed)


# ---------------------------------------------------------------------------- soak
@dataclass
class SoakArgs:
    """Soak test: a long run of the native vector env (or the SB3 adapter) with autoresets."""

    steps: int = option("vector-env steps", 1_000_000)
    num_envs: int = option("environments stepped together", 64)
    max_cycles: int = option("steps per episode", 50)
    scenario: str = option("scenario name", "time-varying")
    set: list[str] = option("scenario override KEY=VALUE", factory=list, metavar="KEY=VALUE")
    seed: int = option("seed of the resets and actions", 0)
    view: str = option("the env stepped: vector (Gymnasium) or sb3 (the SB3 adapter)", "vector",
                       choices=("vector", "sb3"))
    max_rss_growth_mb: float = option("largest RSS growth (MiB) that passes", 50.0)
    json: str | None = option("also write the figures as JSON", None, metavar="PATH")
    progress: bool = option("print progress on stderr", True)

    def validate(self) -> None:
        for name in ("steps", "num_envs", "max_cycles"):
            if getattr(self, name) < 1:
                raise InvalidParameterError(f"--{_flag(name)}: must be >= 1, got {getattr(self, name)}")
        check_seed("--seed", self.seed)
        check_finite("--max-rss-growth-mb", self.max_rss_growth_mb)


# ---------------------------------------------------------------------------- report, figures, tasks
@dataclass
class ReportArgs:
    """Rewrite a consensus-train run's report from its args.json, train.json and final policy."""

    out: str = option("a consensus-train run directory", positional=True)


@dataclass
class FiguresArgs:
    """Figures of the conditions beyond the paper (link failures, imperfect information)."""

    out: str = option("output folder", "docs/figures")
    graph: str = option("graph family", "small-world")
    n_agents: int = option("agents", 30)
    seed: int = option("seed of the instance", 0)
    horizon: float = option("seconds", 20.0)
    dt: float = option("control step in seconds", 0.01)
    k: float = option("feedback gain of the adaptive controller", 5.0)
    gamma: float = option("learning rate of the adaptive controller", 5.0)
    mean_up: float = option("mean time a link stays up (s)", 2.0)
    mean_down: float = option("mean time a link stays down (s)", 0.5)


@dataclass
class TasksArgs:
    """The benchmark tasks and their commands; ``--table``: the benchmark table of trained tasks."""

    table: list[str] = option("report.json files of trained tasks", factory=list, nargs="+",
                              metavar="REPORT")
