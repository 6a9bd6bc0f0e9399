"""`cerevla-data convert DIR --out frames.parquet`: a local LeRobot dataset -> the frames table."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from cerevla_data.cli.runner import add_common
from cerevla_data.lerobot_io import convert, parse_overrides
from cerevla_data.tables import FEATURE_CANDIDATES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="LeRobot dataset (v2.1 / v3.0, local dir) -> frames.parquet",
        description="Convert a local LeRobot dataset (codebase v2.1 or v3.0, e.g. from lerobot-record) into "
        "the frames table, streaming. Videos are not decoded; a dataset without its video files converts.",
    )
    p.add_argument("dataset", metavar="DIR", type=Path, help="dataset root (holds meta/info.json)")
    p.add_argument("--out", required=True, type=Path, help="frames Parquet file to write (atomically)")
    p.add_argument("--map", action="append", default=[], metavar="COLUMN=FEATURE",
                   help=f"take COLUMN from a LeRobot FEATURE (repeatable); columns: {', '.join(FEATURE_CANDIDATES)}")
    p.add_argument("--drop_nonfinite", action="store_true",
                   help="drop episodes with NaN/inf in state or action instead of failing")
    add_common(p)
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> dict[str, Any]:
    summary = convert(args.dataset, args.out, parse_overrides(args.map), args.drop_nonfinite)
    if not args.json:
        for line in _report(summary):
            print(line)
    return summary


def _report(s: dict[str, Any]) -> list[str]:
    mapping = s["mapping"]
    pairs = ", ".join(f"{c} <- {f}" + (" (--map)" if mapping["source"][c] == "--map" else "")
                      for c, f in mapping["columns"].items())
    lines = [f"wrote {s['out']}: {s['episodes']} episodes, {s['frames']} frames "
             f"(LeRobot {s['codebase_version']}, {s['seconds']:.1f} s)", f"mapping: {pairs}"]
    if mapping["ignored"]:
        lines.append(f"ignored features: {', '.join(mapping['ignored'])}")
    if s["videos"]:
        missing = ", ".join(f"{k} ({s['videos'][k]['present']}/{s['videos'][k]['expected']} files)"
                            for k in s["videos_missing"])
        lines.append("videos not decoded" + (f"; missing: {missing} (state-only is fine)" if missing else ""))
    if s["dropped_episodes"]:
        dropped = ", ".join(f"{d['episode_index']} (frame {d['frame_index']})" for d in s["dropped_episodes"])
        lines.append(f"dropped {len(s['dropped_episodes'])} episode(s) with non-finite state/action: {dropped}")
    return lines
