"""`cerevla-eval report RUN_DIR`: the paper's real-robot table (Table III) from the MCAP logs of
`cerevla-deploy run`, one log per trial, on the arm or the twin.

Per trial: steps, span (physical seconds between the first and last tick), the command-jerk proxy
(RMS third difference of the five arm-joint commands sent) and the time-weighted RMS of the
measured arm-joint acceleration (from the logged joint readings and their timestamps, in
rad/s^2). Success comes from the run summary on the twin; on the arm the robot cannot know it:
give `--outcomes FILE.csv` (columns `run,success`, one row per log name). Trials are grouped by
mode; like the paper's real-robot runs they are not paired.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
import math
from pathlib import Path

import numpy as np
import polars as pl

from cerevla_data.atomic import atomic_path, write_parquet
from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.units import JointUnits
from cerevla_deploy.control.runlog import read_ticks
from cerevla_deploy.evaluation.report import motion_table, motion_units, table3_markdown
from cerevla_models.metrics import acceleration_rms, command_jerk_proxy, execution_span

TRIAL_SCHEMA = {"run": pl.String, "mode": pl.String, "success": pl.Boolean, "ticks": pl.Int64, "span_s": pl.Float64,
                "command_jerk": pl.Float64, "accel_rms": pl.Float64, "effective_hz": pl.Float64}


def _to_radians(state: np.ndarray, use_degrees: bool) -> np.ndarray:
    if use_degrees:
        return np.deg2rad(state)

    return JointUnits.from_model(build_model()).to_radians(state)  # the calibration ranges LeRobot uses


def _outcomes(path: Path | None) -> dict[str, bool]:
    if path is None:
        return {}
    try:
        table = pl.read_csv(path, schema_overrides={"run": pl.String, "success": pl.Boolean})
    except (OSError, pl.exceptions.PolarsError) as err:
        raise InputError(path, f"not a readable outcomes CSV with columns run,success ({type(err).__name__})") from None
    if set(table.columns) != {"run", "success"} or table["success"].null_count():
        raise InputError(path, "expected columns run,success (true/false) with a value on every row")
    return dict(table.iter_rows())


def trial_row(log: Path, outcomes: dict[str, bool]) -> dict:
    name = log.name.removesuffix(".mcap")
    summary_path = log.with_name(f"{name}.summary.json")
    try:
        summary = json.loads(summary_path.read_text())
        ticks = read_ticks(log)
    except (OSError, ValueError) as err:
        raise InputError(log, f"not a finished cerevla-deploy run log with its summary ({type(err).__name__})") from None
    success = outcomes.get(name, summary.get("success"))
    if success is None:
        raise InputError(log, "no outcome for this real-robot run: list it in --outcomes (run,success)")
    use_degrees = bool(summary.get("use_degrees", False))
    state = np.array([t["observation"]["state"] for t in ticks], dtype=np.float64)
    sent = np.array([t["a_exec"] for t in ticks], dtype=np.float64)
    stamps = np.array([t["t"] for t in ticks], dtype=np.float64)
    ok = len(ticks) >= 4 and np.all(np.isfinite(state)) and np.all(np.isfinite(sent))
    return {
        "run": name, "mode": summary["mode"], "success": bool(success), "ticks": len(ticks),
        "span_s": execution_span(stamps),
        "command_jerk": command_jerk_proxy(sent) if ok else math.nan,
        "accel_rms": acceleration_rms(_to_radians(state, use_degrees), stamps) if ok else math.nan,
        "effective_hz": summary.get("effective_hz"),
    }


def handle(args: ReportConfig) -> dict:
    logs = sorted(args.run_dir.glob("*.mcap")) if args.run_dir.is_dir() else []
    if not logs:
        raise InputError(args.run_dir, "no finished run logs (*.mcap) in this folder")
    outcomes = _outcomes(args.outcomes)
    trials = pl.DataFrame([trial_row(p, outcomes) for p in logs], schema=TRIAL_SCHEMA)
    modes = list(dict.fromkeys(trials["mode"]))
    table = motion_table(trials, modes)
    out = args.out or args.run_dir
    write_parquet(trials.to_arrow(), out / "trials.parquet")
    lines = ["# cerevla-eval report: real-robot metrics", "", f"- {len(logs)} run logs in `{args.run_dir}`", "",
             table3_markdown(table, motion_units()[0]), "",
             "Mean ± sample standard deviation over successful trials; trials are not paired by initial state.", ""]
    with atomic_path(out / "robot_report.md") as tmp:
        tmp.write_text("\n".join(lines))
    if not args.json:
        print("\n".join(lines))
    return {"report": str(out / "robot_report.md"), "trials": str(out / "trials.parquet"),
            "motion": {r.pop("mode"): r for r in table.to_dicts()}}


@dataclass(kw_only=True)
class ReportConfig(CommandConfig):
    run_dir: Path  # folder of `cerevla-deploy run` logs (NAME.mcap + NAME.summary.json)
    outcomes: Path | None = None  # CSV run,success for real-robot runs (the twin knows its own)
    out: Path | None = None  # output folder (default: RUN_DIR)

    POSITIONAL = ("run_dir",)


CONFIG = ReportConfig
