"""`cerevla-data`: one subcommand per module in this folder, each with `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib

from cerevla_data.cli.runner import build_parser, run

# Subcommands in data-flow order; each module registers its own parser and handler.
COMMANDS = ("info", "convert", "collect", "perceive", "calibrate_error_model", "anchors", "label", "twin_check")


def build() -> argparse.ArgumentParser:
    """The parser of every subcommand."""
    parser = build_parser("cerevla-data", "LeRobot episodes -> labelled Parquet tables, and the SO-101 twin.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"cerevla_data.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build(), argv)
