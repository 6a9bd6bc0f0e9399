"""`cerevla-eval`: the paired evaluation of execution modes, and its two subcommands `tune` (each
governed row's thresholds chosen in closed loop) and `report` (Table III from run logs)."""

from __future__ import annotations

import argparse
import sys

from cerevla_data.cli.runner import add_common, build_parser, run, summary_of
from cerevla_deploy.evaluation import evaluate, run_report, tune

SUBCOMMANDS = {"tune": "cerevla-eval tune --thresholds thr.json ...", "report": "cerevla-eval report RUN_DIR"}


def build_report() -> argparse.ArgumentParser:
    p = build_parser("cerevla-eval report", summary_of(run_report.__doc__))
    run_report.register(p)
    add_common(p)
    return p


def epilog() -> str:
    docs = {"tune": tune.__doc__, "report": run_report.__doc__}
    return "subcommands (each with its own --help):\n" + "\n".join(
        f"  {usage}\n      {summary_of(docs[name])}" for name, usage in SUBCOMMANDS.items())


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["report"]:
        return run(build_report(), argv[1:])
    if argv[:1] == ["tune"]:
        return run(tune.build(), argv[1:])
    return run(evaluate.build(epilog()), argv)


if __name__ == "__main__":
    sys.exit(main())
