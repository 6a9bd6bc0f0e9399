"""`cerevla-data info DIR`: what a local LeRobot dataset (v2.1 / v3.0) holds, read from its metadata
only: version, robot, fps, episodes, frames, features, tasks and videos, and how `convert` would map
its features."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.lerobot_io import DatasetMeta, detect, parse_overrides, read_meta
from cerevla_data.lerobot_io.mapping import REQUIRED_FEATURES

SHOWN_TASKS = 10


@dataclass(kw_only=True)
class InfoConfig(CommandConfig):
    dataset: Path  # dataset root (holds meta/info.json)
    map: list[str] = field(default_factory=list)  # preview a convert --map override COLUMN=FEATURE (repeatable)

    POSITIONAL = ("dataset",)


CONFIG = InfoConfig


def summarize(meta: DatasetMeta, overrides: dict[str, str] | None = None) -> dict[str, Any]:
    mapping = detect(meta, overrides)
    return {
        "path": str(meta.root),
        "codebase_version": meta.version,
        "robot_type": meta.info.get("robot_type"),
        "fps": meta.fps,
        "episodes": len(meta.episodes),
        "frames": meta.total_frames,
        "data_files": len(meta.data_files),
        "features": {k: {"dtype": f.get("dtype"), "shape": f.get("shape")} for k, f in meta.features.items()},
        "tasks": [{"task_index": i, "task": t} for i, t in sorted(meta.tasks.items())],
        "videos": {k: {"present": p, "expected": n} for k, (p, n) in meta.videos.items()},
        "videos_present": bool(meta.videos) and all(p == n for p, n in meta.videos.values()),
        "mapping": mapping.describe(),
        "missing_required": [c for c in REQUIRED_FEATURES if c not in mapping.columns],
    }


def handle(args: InfoConfig) -> dict[str, Any]:
    summary = summarize(read_meta(args.dataset), parse_overrides(args.map))
    if not args.json:
        for line in _report(summary):
            print(line)
    return summary


def _report(s: dict[str, Any]) -> list[str]:
    seconds = s["frames"] / s["fps"] if s["fps"] else float("nan")
    lines = [s["path"],
             f"  LeRobot {s['codebase_version']}  robot {s['robot_type']}  {s['fps']} fps",
             f"  {s['episodes']} episodes, {s['frames']} frames ({seconds:.1f} s), {s['data_files']} data file(s)",
             "features:"]
    column_of = {f: c for c, f in s["mapping"]["columns"].items()}
    width = max(map(len, s["features"]), default=0)
    for name, f in s["features"].items():
        if name in column_of:
            note = f"-> {column_of[name]}"
        elif name in s["videos"]:
            v = s["videos"][name]
            state = "present" if v["present"] == v["expected"] else "missing"
            note = f"video, {state} ({v['present']}/{v['expected']} files)"
        elif name in s["mapping"]["ignored"]:
            note = "not converted"
        else:
            note = ""
        lines.append(f"  {name:<{width}}  {f['dtype']!s:<8} {f['shape']!s:<14} {note}".rstrip())
    lines.append(f"tasks ({len(s['tasks'])}):")
    lines += [f"  {t['task_index']}  {t['task']}" for t in s["tasks"][:SHOWN_TASKS]]
    if len(s["tasks"]) > SHOWN_TASKS:
        lines.append(f"  ... {len(s['tasks']) - SHOWN_TASKS} more")
    if s["videos"] and not s["videos_present"]:
        lines.append("videos: missing or incomplete; convert is state-only either way")
    for column in s["missing_required"]:
        lines.append(f"no {column} feature detected: pass convert --map {column}=FEATURE")
    return lines
