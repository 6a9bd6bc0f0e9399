"""`cerevla-data label`: convert -> anchors -> replays -> features -> labels.parquet.

Work happens in `<out>.work/`: the frames table (when the input is a LeRobot dataset), the
anchors, and one shard per episode, each written atomically. `--resume` keeps the shards whose
configuration matches and labels only the missing episodes; the final table is assembled in
(episode, frame) order, so it is byte-identical whatever the worker count, executor or
interruptions.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from cerevla_data import __version__
from cerevla_data.atomic import write_json, write_parquet
from cerevla_data.errors import InputError
from cerevla_data.labels.anchors import AnchorConfig, select_anchors
from cerevla_data.labels.executors import run_local, run_ray
from cerevla_data.labels.replay import EnvReplayer, LabelConfig, Replayer, make_replayer
from cerevla_data.tables import FEATURE_NAMES, LABEL_KEYS
from cerevla_data.tables_io import read_table

REPLAY_COLUMNS = ("sim_state", "action", "action_native", "action_nominal")


@dataclass(frozen=True)
class JobConfig:
    label: LabelConfig = field(default_factory=LabelConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    h1: str = "geometric"
    workers: int = 1
    executor: str = "local"
    address: str | None = None
    resume: bool = False
    audit: int = 0
    features_only: bool = False

    def identity(self) -> dict:
        """What the labels depend on (not how they were computed): provenance and resume key."""
        return {"label": asdict(self.label), "anchors": asdict(self.anchors), "h1": self.h1}


def load_frames(source: Path, work: Path) -> tuple[pl.DataFrame, Path]:
    """A frames.parquet as is, or a LeRobot dataset directory converted into the work dir."""
    if source.is_dir():
        from cerevla_data.lerobot_io import convert

        frames_path = work / "frames.parquet"
        if not frames_path.exists():
            convert(source, frames_path)
    else:
        frames_path = source
    return read_table(frames_path), frames_path


def fingerprint(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _check_replayable(frames: pl.DataFrame, path: Path, rep_state_size: int) -> None:
    missing = [c for c in REPLAY_COLUMNS if c not in frames.columns]
    if missing:
        raise InputError(
            path,
            f"no {', '.join(missing)}: replay labelling needs the twin's sim_state snapshots and native/nominal "
            "actions (recorded by `cerevla-data collect`); a real-robot recording can still get its 21-d features "
            "with --features-only",
        )
    sizes = frames.select(pl.col("sim_state").list.len().unique())["sim_state"].to_list()
    if sizes != [rep_state_size]:
        raise InputError(path, f"sim_state has length {sizes}, the --task's simulator state has {rep_state_size}: another task, scene or MuJoCo version")
    for col in REPLAY_COLUMNS:
        bad = frames.filter(~pl.col(col).list.eval(pl.element().is_finite()).list.all())
        if bad.height:
            r = bad.row(0, named=True)
            raise InputError(path, f"non-finite {col} at episode {r['episode_index']} frame {r['frame_index']}")


def _episode_arrays(ep: pl.DataFrame) -> dict[str, np.ndarray]:
    return {c: np.array(ep[c].to_list(), dtype=np.float64) for c in REPLAY_COLUMNS}


def run(source: Path, out: Path, cfg: JobConfig) -> dict:
    t0 = time.perf_counter()
    work = out.with_name(out.name + ".work")
    if not cfg.resume and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    frames, frames_path = load_frames(source, work)
    from cerevla_data.labels.features import compute_features
    from cerevla_data.labels.h1 import make_h1

    from cerevla_data.sim.backends import check_task, delta_actions, time_limit_of

    check_task(cfg.label.task)
    h1 = make_h1(cfg.h1, task=cfg.label.task)
    feature_args = {"time_limit": time_limit_of(cfg.label.task), "delta_actions": delta_actions(cfg.label.task)}
    if cfg.features_only:
        feats = compute_features(frames, h1, **feature_args)
        write_parquet(feats.to_arrow(), out, {"cerevla.provenance": json.dumps(_provenance(frames_path, cfg))})
        shutil.rmtree(work)
        return {"out": str(out), "rows": feats.height, "features_only": True, "seconds": round(time.perf_counter() - t0, 2)}

    rep = make_replayer(cfg.label.task)
    _check_replayable(frames, frames_path, rep.state_size)
    anchors = select_anchors(frames, cfg.anchors, str(frames_path))
    write_parquet(anchors.to_arrow(), work / "anchors.parquet")

    identity = {**cfg.identity(), "frames": fingerprint(frames_path)}
    stamp = work / "config.json"
    if stamp.exists() and json.loads(stamp.read_text()) != identity:
        raise InputError(work, "--resume: these shards were made with another configuration or input; rerun without --resume")
    write_json(identity, stamp)

    shards = work / "shards"
    shards.mkdir(exist_ok=True)
    episodes = frames.sort("episode_index", "frame_index").partition_by("episode_index", as_dict=True)
    jobs = []
    for (e,), rows in anchors.group_by("episode_index", maintain_order=True):
        if (shards / f"episode_{e:06d}.parquet").exists():
            continue
        ep = episodes[(e,)]
        pos = rows["frame_index"].to_numpy() - ep["frame_index"][0]
        jobs.append({"episode_index": e, "arrays": _episode_arrays(ep), "rows": pos,
                     "stages": rows["stage"].to_numpy(), "cfg": cfg.label})
    done_before = anchors["episode_index"].n_unique() - len(jobs)
    t_replay = time.perf_counter()
    results = run_ray(jobs, cfg.workers, cfg.address) if cfg.executor == "ray" else run_local(jobs, cfg.workers)
    anchors_of = anchors.select("episode_index", "frame_index", "stage").partition_by("episode_index", as_dict=True)
    for e, res in tqdm(results, total=len(jobs), desc="label", unit="episode", disable=None):
        keys = anchors_of[(e,)]
        shard = keys.with_columns(pl.lit(cfg.label.k, pl.Int32).alias("k"), *(pl.Series(c, v) for c, v in res.items()))
        write_parquet(shard.to_arrow(), shards / f"episode_{e:06d}.parquet")
    replay_s = time.perf_counter() - t_replay
    labelled_now = int(anchors.filter(pl.col("episode_index").is_in([j["episode_index"] for j in jobs])).height)

    labels = pl.concat([pl.read_parquet(p) for p in sorted(shards.glob("episode_*.parquet"))]) if anchors.height else None
    table = _assemble(labels, compute_features(frames, h1, **feature_args))
    audit = _audit(rep, episodes, anchors, cfg) if cfg.audit else None
    write_parquet(table.to_arrow(), out, {"cerevla.provenance": json.dumps({**_provenance(frames_path, cfg), "frames": identity["frames"]})})
    shutil.rmtree(work)
    counts = {str(k): int((table["label"] == k).sum()) for k in (-1, 0, 1)}
    return {
        "out": str(out), "anchors": table.height, "labels": counts, "episodes": int(anchors["episode_index"].n_unique()),
        "resumed_episodes": done_before, "anchors_per_s": round(labelled_now / replay_s, 1) if labelled_now else None,
        "audit": audit, "workers": cfg.workers, "executor": cfg.executor, "seconds": round(time.perf_counter() - t0, 2),
    }


def _assemble(labels: pl.DataFrame | None, feats: pl.DataFrame) -> pl.DataFrame:
    schema = pl.from_arrow(pa.schema(list(LABEL_KEYS.items())).empty_table()).schema
    labels = pl.DataFrame(schema=schema) if labels is None else labels.cast(schema)
    joined = labels.join(feats, on=["episode_index", "frame_index"], how="left")
    return joined.sort("episode_index", "frame_index").select(*LABEL_KEYS, *FEATURE_NAMES)


def _provenance(frames_path: Path, cfg: JobConfig) -> dict:
    meta = pq.read_schema(frames_path).metadata or {}
    source = {k.decode(): v.decode() for k, v in meta.items() if k.decode().startswith("cerevla")}
    return {"package": f"cerevla {__version__}", "config": cfg.identity(), "source": source}


def _audit(rep: Replayer | EnvReplayer, episodes: dict, anchors: pl.DataFrame, cfg: JobConfig) -> dict:
    """Replay from each sampled anchor's episode start with the executed actions: X_t must match."""
    picks = anchors.sample(min(cfg.audit, anchors.height), seed=cfg.anchors.seed).sort("episode_index", "frame_index")
    worst, checked = 0.0, 0
    for e, t in picks.select("episode_index", "frame_index").iter_rows():
        arr = _episode_arrays(episodes[(e,)].filter(pl.col("frame_index") <= t))
        got = rep.replay_from(arr["sim_state"][0], rep.to_ctrl(arr["action"][:-1]))
        worst = max(worst, float(np.abs(got - arr["sim_state"][-1]).max()))
        checked += 1
    return {"anchors": checked, "max_abs_diff": worst, "exact": worst == 0.0}
