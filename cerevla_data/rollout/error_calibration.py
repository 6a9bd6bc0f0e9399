"""`cerevla-data calibrate-error-model`: the rendered estimator measured against its ray-cast
emulation on twin episodes, and the error model fitted to the difference.

Episodes run closed loop with the rendered estimator as the perception source (the view the
`estimator` source is: same cameras, size, estimator and RobotObs), by default under `expert`,
`base` and `frr` with the `noisy_expert` stand-in, so approach, grasp, carry, release and
failures all occur; the modes the model will stand in for can be named instead (a learned
`frr:DIR` residual, `frr_mod`, and the governed modes with their H5 and thresholds). Every mode
runs the same seeds (placements). Per tick the rendered estimator's camera
estimates are recorded beside the emulation's on the same state. Work goes to `<out>.work/` as
one Parquet shard per episode, written atomically by whichever process ran it (this one, a pool
or Ray: `cerevla_data.rollout.pool`); `--resume` keeps finished shards. The
model's persistence (how long a draw holds) is the lag-1 autocorrelation of the rendered
estimator's per-camera errors over consecutive ticks of these episodes.
"""

from __future__ import annotations

import json
import shutil
import time
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from tqdm import tqdm

from cerevla_data.atomic import write_json, write_parquet
from cerevla_data.errors import InputError
from cerevla_data.perception.error_model import ANY, ErrorModel, MIN_EVENTS, PLACES, write_error_model
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.rollout.pool import Retries, run_episodes
from cerevla_data.rollout.runner import Runner
from cerevla_data.runtime.modes import MODES
from cerevla_data.runtime.observation import RobotObs, perceived
from cerevla_data.runtime.sources import governed_evaluator
from cerevla_data.sim.error_view import Emulation, place
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.twin import Observation, Twin
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE

DEFAULT_MODES = ("expert", "base", "frr")
RESIDUAL = "noisy_expert"


def _camera_columns(prefix: str, e) -> dict[str, Any]:
    seen = e is not None
    return {f"{prefix}_seen": seen, f"{prefix}_xyz": e.xyz.tolist() if seen else [np.nan] * 3,
            f"{prefix}_conf": e.confidence if seen else 0.0, f"{prefix}_at": bool(seen and e.at_grasp),
            f"{prefix}_pixels": e.pixels if seen else 0.0}


class RecordingView:
    """The `estimator` perception source on the twin, recording per tick its camera estimates
    (before they are combined) beside the ray-cast emulation's, on the same rendered state."""

    def __init__(self, twin: Twin, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE):
        w, h = image_size
        self.twin = twin
        self.cameras = TwinCameras(width=w, height=h, scene=twin.task.scene)
        self.estimator = OrangeEstimator(twin_perception_config(self.cameras, twin.task.scene))
        self.emulation = Emulation(twin, self.estimator, self.cameras)
        self.rows: list[dict[str, Any]] = []

    def reset(self, seed: int) -> None:
        self.rows = []

    def __call__(self, o: Observation) -> RobotObs:
        est = self.estimator
        images = self.cameras.render(self.twin.physics.data)
        rendered, grasp, _ = est.camera_estimates(est.blobs(images), o.joints)
        views, emulated, _ = self.emulation(o, posed=True)
        r, e = est.combine(rendered, grasp), est.combine(emulated, grasp)
        row = {"tick": self.twin.tick, "place": PLACES.index(place(self.twin, o)), "truth": o.env_state[:3].tolist(),
               "t_grasped": bool(o.grasped), "t_stage": int(o.stage),
               "r_known": r.known, "r_xyz": r.xyz.tolist(), "r_held": r.held, "r_stage": est.stage(r),
               "e_known": e.known, "e_xyz": e.xyz.tolist(), "e_held": e.held, "e_stage": est.stage(e)}
        for cam in est.config.cameras:
            row[f"{cam}.fraction"] = views[cam].fraction
            for prefix, per_cam in (("e", emulated), ("r", rendered)):
                row.update({f"{cam}.{k}": v for k, v in _camera_columns(prefix, per_cam[cam]).items()})
        self.rows.append(row)
        return perceived(o, est, r, images)

    def table(self) -> pl.DataFrame:
        return pl.DataFrame(self.rows).with_columns(
            pl.col(c).cast(pl.Array(pl.Float64, 3)) for c in self.rows[0] if c.endswith("xyz") or c == "truth")

    def close(self) -> None:
        self.cameras.close()


def records(table: pl.DataFrame) -> dict[str, np.ndarray]:
    """Column name -> numpy (xyz columns (n, 3)), what `ErrorModel.fit` reads."""
    return {c: table[c].to_numpy() for c in table.columns}


class Governors:
    """Each governed mode's consequence layer (one H5, each mode's thresholds), built once; None
    for the other modes. `described` is what the calibration records of them."""

    def __init__(self, h5: str | None, thresholds: str | None, modes, perception: str = "estimator"):
        governed = [m for m in modes if MODES[m].governed]
        if governed and h5 is None:
            raise InputError(None, f"mode(s) {', '.join(governed)} are governed: they need --h5")
        self.evaluators = {m: governed_evaluator(h5, thresholds, m, perception, DEFAULT_TASK) for m in governed}
        self.described = {m: d for m, (_, d) in self.evaluators.items()}

    def __call__(self, mode: str):
        return self.evaluators[mode][0] if mode in self.evaluators else None


@dataclass(frozen=True)
class CalibrationConfig:
    """What a worker process needs to run calibration episodes (models are read by path)."""

    modes: tuple[str, ...]
    image_size: tuple[int, int]
    residual: str
    h5: str | None
    thresholds: str | None
    work: str  # the shards' folder


class Calibration:
    """The twin, the recording view and the governors of one calibration, built once per process;
    `run(mode, seed)` writes that episode's shard and returns (ticks, rendering seconds)."""

    def __init__(self, cfg: CalibrationConfig):
        self.cfg = cfg
        self.governors = Governors(cfg.h5, cfg.thresholds, cfg.modes)
        self.twin = Twin()
        self.view = RecordingView(self.twin, cfg.image_size)
        self.runner = Runner(self.twin, cfg.residual, view=self.view)

    def run(self, mode: str, seed: int) -> tuple[int, float]:
        t = time.perf_counter()
        self.runner.evaluator = self.governors(mode)
        ep = self.runner.run(seed, mode)
        seconds = time.perf_counter() - t
        table = self.view.table().with_columns(pl.lit(mode).alias("mode"), pl.lit(seed).alias("seed"),
                                               pl.lit(ep.success).alias("success"))
        write_parquet(table.to_arrow(), shard(Path(self.cfg.work), mode, seed))
        return ep.ticks, seconds

    def close(self) -> None:
        self.view.close()


def shard(work: Path, mode: str, seed: int) -> Path:
    return work / f"{mode}-{seed:06d}.parquet"


def _identity(modes, image_size, view: RecordingView, residual: str, governors: Governors) -> dict[str, Any]:
    return {"modes": list(modes), "residual": residual, "image_size": list(image_size),
            "max_samples": view.emulation.caster.max_samples, "perception": view.estimator.config.to_dict(),
            **({"governors": governors.described} if governors.described else {})}


def calibrate(episodes: int, seed: int, out: Path, modes=DEFAULT_MODES, image_size=DEFAULT_IMAGE_SIZE,
              resume: bool = False, records_out: Path | None = None, residual: str = RESIDUAL,
              h5: str | None = None, thresholds: str | None = None, workers: int = 1, executor: str = "local",
              address: str | None = None) -> dict[str, Any]:
    """`episodes` seeds (seed, seed+1, ...) under each mode -> the error model at `out` (and the
    per-tick measurements at `records_out`). `residual` drives the frr modes; the governed modes
    run the consequence layer of `h5` with their `thresholds`. Episodes run on `workers`
    processes or Ray (`executor`, `address`); the model is the same for any of them."""
    if episodes < 1:
        raise InputError(None, f"--episodes must be at least 1, got {episodes}")
    t0 = time.perf_counter()
    work = out.with_name(out.name + ".work")
    if not resume and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    cfg = CalibrationConfig(tuple(modes), tuple(image_size), residual, h5, thresholds, str(work))
    local = Calibration(cfg)
    identity = _identity(modes, image_size, local.view, residual, local.governors)
    stamp = work / "config.json"
    if stamp.exists() and json.loads(stamp.read_text()) != identity:
        raise InputError(work, "--resume: these shards were made with other modes, image size or cameras; "
                         "rerun without --resume")
    write_json(identity, stamp)
    jobs = [(m, s) for m in modes for s in range(seed, seed + episodes)]
    todo = [job for job in jobs if not shard(work, *job).exists()]
    rendered_ticks, rendered_s = 0, 0.0
    try:
        with ExitStack() as stack:
            if workers == 1 and executor == "local":
                results = (local.run(*job) for job in todo)
            else:
                results = run_episodes(Calibration, cfg, todo, workers, executor, address, stack, Retries(),
                                       "cerevla-data calibrate-error-model")
            for ticks, seconds in tqdm(results, total=len(todo), desc="calibrate", unit="episode", disable=None):
                rendered_ticks, rendered_s = rendered_ticks + ticks, rendered_s + seconds
    finally:
        local.close()
    view = local.view
    shards, episodes_meta = [pl.read_parquet(shard(work, *job)) for job in jobs], []
    table = pl.concat(shards)
    for (mode, s), ep in table.group_by("mode", "seed", maintain_order=True):
        episodes_meta.append({"mode": mode, "seed": s, "ticks": ep.height, "success": bool(ep["success"][0])})
    figures = agreement(table, view.estimator.config.cameras)
    calibration = {**identity, "episodes_per_mode": episodes, "seeds": [seed, seed + episodes - 1],
                   "ticks": table.height, "episodes": episodes_meta, "figures": figures}
    calibration.pop("perception"), calibration.pop("max_samples")
    model = ErrorModel(view.estimator.config, calibration, identity["max_samples"]).fit(records(table))
    if records_out is not None:
        write_parquet(table.to_arrow(), records_out)
    write_error_model(model, out)
    shutil.rmtree(work)
    own = sum(1 for k, st in model.classes_.items() if ANY not in k and st.n_seen >= MIN_EVENTS)
    return {"out": str(out), "episodes": len(jobs), "ticks": table.height, "modes": list(modes),
            "seeds": [seed, seed + episodes - 1], "classes": len(model.classes_), "classes_with_own_stats": own,
            **figures, "persistence": {"value": model.persistence_, **model.persistence_fit_},
            "rendered_ticks_per_s": round(rendered_ticks / rendered_s, 1) if rendered_s else None,
            "seconds": round(time.perf_counter() - t0, 1)}


def agreement(table: pl.DataFrame, cameras) -> dict[str, Any]:
    """The rendered estimator against the truth, and the emulation (before sampling) against it."""
    def err(prefix: str) -> np.ndarray:
        known = table[f"{prefix}_known"].to_numpy()
        d = table[f"{prefix}_xyz"].to_numpy()[known] - table["truth"].to_numpy()[known]
        return np.linalg.norm(d, axis=1) * 1e3

    r, e = err("r"), err("e")
    out = {"rendered_median_err_mm": round(float(np.median(r)), 2) if len(r) else None,
           "rendered_p95_err_mm": round(float(np.percentile(r, 95)), 2) if len(r) else None,
           "rendered_miss_rate": round(1 - float(table["r_known"].mean()), 4),
           "emulation_median_err_mm": round(float(np.median(e)), 2) if len(e) else None,
           "emulation_miss_rate": round(1 - float(table["e_known"].mean()), 4),
           "emulation_held_agreement": round(float((table["e_held"] == table["r_held"]).mean()), 4),
           "emulation_stage_agreement": round(float((table["e_stage"] == table["r_stage"]).mean()), 4)}
    for cam in cameras:
        out[f"emulation_{cam}_seen_agreement"] = round(float((table[f"{cam}.e_seen"] == table[f"{cam}.r_seen"]).mean()), 4)
    return out
