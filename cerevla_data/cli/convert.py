"""`cerevla-data convert DIR --out frames.parquet`: a local LeRobot dataset (codebase v2.1 or v3.0, e.g.
from lerobot-record) -> the frames table, streaming. Videos are not decoded; a dataset without its
video files converts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.lerobot_io import convert, parse_overrides


@dataclass(kw_only=True)
class ConvertConfig(CommandConfig):
    dataset: Path  # dataset root (holds meta/info.json); videos are not decoded, so one without its videos converts
    out: Path  # frames Parquet file to write (atomically)
    map: list[str] = field(default_factory=list)  # take COLUMN from a LeRobot FEATURE: COLUMN=FEATURE (repeatable)
    drop_nonfinite: bool = False  # drop episodes with NaN/inf in state or action instead of failing

    POSITIONAL = ("dataset",)


CONFIG = ConvertConfig


def handle(args: ConvertConfig) -> dict[str, Any]:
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
