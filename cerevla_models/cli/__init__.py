"""`cerevla-models`: one subcommand per module in this folder, each with `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib

from cerevla_data.cli.runner import build_parser, run

# Subcommands in data-flow order; each module registers its own parser and handler.
COMMANDS = ("fit_h5", "choose_thresholds", "train_frr", "train_rssm", "train_nominal", "train_dynamics",
            "train_handoff", "export")


def build() -> argparse.ArgumentParser:
    """The parser of every subcommand."""
    parser = build_parser("cerevla-models", "Fit H5, choose governor thresholds, train FRR / RSSM / nominal / peer models, export them to ONNX.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"cerevla_models.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run(build(), argv)
