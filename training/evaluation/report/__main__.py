"""``python -m training.evaluation.report OUT``: rewrite a ``consensus-train`` run's report from its
``args.json``, ``train.json`` and final policy (:mod:`training.evaluation.report`)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from consensus_env.errors import InvalidParameterError
from training import cli
from training.args import option, read_json
from training.checkpoint import POLICY_DIR
from training.evaluation.report import write_report
from training.train import TrainArgs

PROG = "python -m training.evaluation.report"


@dataclass
class ReportArgs:
    """Rewrite a consensus-train run's report from its args.json, train.json and final policy."""

    out: str = option("a consensus-train run directory", positional=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Rewrite a run's report from its args.json, train.json and final policy."""
    def body(ns: ReportArgs) -> None:
        out = Path(ns.out)
        args = TrainArgs.from_json(read_json(out / "args.json", "args.json"), str(out / "args.json"))
        args.out = str(out)
        args.validate()
        training = read_json(out / "train.json", "train.json")
        if not isinstance(training, dict):
            raise InvalidParameterError(f"{out / 'train.json'}: not the train.json of a consensus-train run")
        prefix = "rllib" if training.get("framework") == "rllib" else "sb3"
        write_report(args, out / POLICY_DIR, training, prefix)
        print((out / "report.md").read_text(encoding="utf-8"))

    return cli.main(PROG, ReportArgs, body, argv, description=ReportArgs.__doc__)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
