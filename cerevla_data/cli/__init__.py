"""`cerevla-data`: one subcommand per module in this folder (its `CONFIG`, `handle` and docstring)."""

from __future__ import annotations

from cerevla_data.config.command import Command, Tool

# Subcommands in data-flow order.
TOOL = Tool("cerevla-data", "LeRobot episodes -> labelled Parquet tables, and the simulators that make them.", tuple(
    Command(name.replace("_", "-"), f"cerevla_data.cli.{name}")
    for name in ("info", "convert", "merge", "collect", "perceive", "calibrate_error_model", "anchors", "label", "twin_check")))


def main(argv: list[str] | None = None) -> int:
    return TOOL.main(argv)
