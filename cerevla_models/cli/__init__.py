"""`cerevla-models`: one subcommand per module in this folder (its `CONFIG`, `handle` and docstring)."""

from __future__ import annotations

from cerevla_data.config.command import Command, Tool

# Subcommands in data-flow order.
TOOL = Tool("cerevla-models", "Fit H5, choose governor thresholds, train FRR / RSSM / nominal / peer models, "
            "export them to ONNX.", tuple(
                Command(name.replace("_", "-"), f"cerevla_models.cli.{name}")
                for name in ("fit_h5", "choose_thresholds", "train_frr", "train_rssm", "train_nominal",
                             "train_dynamics", "train_handoff", "export")))


def main(argv: list[str] | None = None) -> int:
    return TOOL.main(argv)
