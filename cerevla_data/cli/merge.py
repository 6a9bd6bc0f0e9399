"""`cerevla-data merge A.parquet B.parquet ... --out C.parquet`: frames tables of one robot -> one table
(episodes renumbered in input order, task_index over the union of the tasks), e.g. the nominal's
episodes and those collected under an earlier FRR, or every task of a suite, for one `train-frr`;
or labels tables made the same way (H1, K, eps, perception, time limit) -> one, for a suite's
`fit-h5` and `choose-thresholds`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.tables_merge import merge_tables


@dataclass(kw_only=True)
class MergeConfig(CommandConfig):
    tables: list[Path]  # frames tables (`cerevla-data convert`: one robot, fps, column set) or labels tables
    out: Path  # the merged Parquet file to write (atomically)

    POSITIONAL = ("tables",)


CONFIG = MergeConfig


def handle(args: MergeConfig) -> dict[str, Any]:
    summary = merge_tables(args.tables, args.out)
    if not args.json:
        parts = ", ".join(f"{m['table']} ({m['episodes']}, {m['mode']})" for m in summary["merged"])
        print(f"wrote {summary['out']}: {summary['episodes']} episodes, {summary['frames']} {'frames' if summary['table'] == 'frames' else 'anchors'}, "
              f"{len(summary['tasks'])} task(s) from {parts}")
    return summary
