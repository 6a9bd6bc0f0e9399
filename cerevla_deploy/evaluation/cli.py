"""`cerevla-eval`: the paired evaluation of execution modes (`evaluate`, the default), and its
subcommands `tune` (each governed row's thresholds chosen in closed loop), `suite` (Table I over a
suite's per-task runs) and `report` (Table III from run logs)."""

from __future__ import annotations

from cerevla_data.config.command import Command, Tool

TOOL = Tool("cerevla-eval", "Paired evaluation of the execution modes on the twin or LIBERO (Tables I-III).", (
    Command("evaluate", "cerevla_deploy.evaluation.evaluate"),
    Command("tune", "cerevla_deploy.evaluation.tune"),
    Command("suite", "cerevla_deploy.evaluation.suite"),
    Command("report", "cerevla_deploy.evaluation.run_report"),
), default="evaluate")


def main(argv: list[str] | None = None) -> int:
    return TOOL.main(argv)
