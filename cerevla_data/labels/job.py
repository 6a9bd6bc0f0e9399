"""`cerevla-data label`: convert -> anchors -> replays -> features -> labels.parquet.

Work happens in `<out>.work/`: the frames table (when the input is a LeRobot dataset), the
anchors, and one shard per episode, each written atomically. The episodes still to label are
grouped into blocks of about BLOCK_ANCHORS anchors (consecutive episodes): a block is one kernel
call on all threads, or one task for a worker process. `--resume` keeps the shards whose
configuration matches and labels only the missing episodes; the final table is assembled in
(episode, frame) order, so it is byte-identical whatever the thread or worker count, executor or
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
from cerevla_data.labels.executors import cached_replayer, run_local, run_ray
from cerevla_data.labels.features import compute_features
from cerevla_data.labels.h1 import make_h1
from cerevla_data.labels.replay import LabelConfig, Replayer, anchor_inputs
from cerevla_data.lerobot_io import convert
from cerevla_data.seeds import frames_seeds
from cerevla_data.sim.backends import check_task, delta_actions, time_limit_of
from cerevla_data.tables import FEATURE_NAMES, LABEL_KEYS
from cerevla_data.tables_io import read_table

REPLAY_COLUMNS = ("sim_state", "action", "action_native", "action_nominal")
BLOCK_ANCHORS = 256  # per kernel call: a few seconds of one core's physics, the unit of resume


@dataclass(frozen=True)
class JobConfig:
    label: LabelConfig = field(default_factory=LabelConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    h1: str = "geometric"
    workers: int = 1
    threads: int = 1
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
            "with --features_only",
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
    return {c: np.asarray(ep[c].explode().to_numpy(), dtype=np.float64).reshape(ep.height, -1) for c in REPLAY_COLUMNS}


def _blocks(pending: list[tuple[int, pl.DataFrame]]) -> list[list[tuple[int, pl.DataFrame]]]:
    """Consecutive (episode, anchors) groups; a block closes once it holds BLOCK_ANCHORS anchors."""
    blocks, size = [], BLOCK_ANCHORS
    for item in pending:
        if size >= BLOCK_ANCHORS:
            blocks.append([])
            size = 0
        blocks[-1].append(item)
        size += item[1].height
    return blocks


def anchor_batch(episodes: dict, groups: list[tuple[int, pl.DataFrame]], k: int) -> tuple[np.ndarray, ...]:
    """Kernel inputs (X_t, native prefixes, nominal prefixes, stages) for (episode, anchor rows) groups.

    `episodes`: the frames partitioned by episode_index, each sorted by frame_index.
    """
    parts = []
    for e, rows in groups:
        ep = episodes[(e,)]
        parts.append(anchor_inputs(_episode_arrays(ep), rows["frame_index"].to_numpy() - ep["frame_index"][0], k))
    states, native, nominal = (np.concatenate(p) for p in zip(*parts))
    return states, native, nominal, np.concatenate([rows["stage"].to_numpy() for _, rows in groups])


def partition_episodes(frames: pl.DataFrame) -> dict:
    return frames.sort("episode_index", "frame_index").partition_by("episode_index", as_dict=True)


def anchor_groups(anchors: pl.DataFrame) -> list[tuple[int, pl.DataFrame]]:
    """(episode, its anchors' episode_index/frame_index/stage) in episode order."""
    keys = anchors.select("episode_index", "frame_index", "stage")
    return [(e, rows) for (e,), rows in keys.group_by("episode_index", maintain_order=True)]


def _block_job(i: int, block: list[tuple[int, pl.DataFrame]], episodes: dict, cfg: JobConfig) -> dict:
    states, native, nominal, stages = anchor_batch(episodes, block, cfg.label.k)
    return {"block": i, "states": states, "native": native, "nominal": nominal, "stages": stages,
            "cfg": cfg.label, "threads": cfg.threads}


def _label_shards(pending: list[tuple[int, pl.DataFrame]], episodes: dict, shards: Path, cfg: JobConfig) -> None:
    """Label the pending (episode, anchors) groups block by block; one shard file per episode."""
    shards.mkdir(exist_ok=True)
    blocks = _blocks(pending)
    if not blocks:
        return
    jobs = (_block_job(i, b, episodes, cfg) for i, b in enumerate(blocks))
    if cfg.executor == "ray":
        results = run_ray(jobs, cfg.workers, cfg.threads, cfg.address)
    else:
        results = run_local(jobs, cfg.workers, cfg.label.task, cfg.threads)
    with tqdm(total=sum(rows.height for _, rows in pending), desc="label", unit="anchor", disable=None) as bar:
        for i, res in results:
            at = 0
            for e, rows in blocks[i]:
                part = (pl.Series(c, v[at : at + rows.height]) for c, v in res.items())
                shard = rows.with_columns(pl.lit(cfg.label.k, pl.Int32).alias("k"), *part)
                write_parquet(shard.to_arrow(), shards / f"episode_{e:06d}.parquet")
                at += rows.height
            bar.update(at)


def run(source: Path, out: Path, cfg: JobConfig) -> dict:
    t0 = time.perf_counter()
    work = out.with_name(out.name + ".work")
    if not cfg.resume and work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    frames, frames_path = load_frames(source, work)


    check_task(cfg.label.task)
    h1 = make_h1(cfg.h1, task=cfg.label.task)
    feature_args = {"time_limit": time_limit_of(cfg.label.task), "delta_actions": delta_actions(cfg.label.task)}
    if cfg.features_only:
        feats = compute_features(frames, h1, **feature_args)
        write_parquet(feats.to_arrow(), out, {"cerevla.provenance": json.dumps(_provenance(frames_path, cfg))})
        shutil.rmtree(work)
        return {"out": str(out), "rows": feats.height, "features_only": True, "seconds": round(time.perf_counter() - t0, 2)}

    rep = cached_replayer(cfg.label.task, cfg.threads)
    _check_replayable(frames, frames_path, rep.state_size)
    anchors = select_anchors(frames, cfg.anchors, str(frames_path))
    write_parquet(anchors.to_arrow(), work / "anchors.parquet")

    identity = {**cfg.identity(), "frames": fingerprint(frames_path)}
    stamp = work / "config.json"
    if stamp.exists() and json.loads(stamp.read_text()) != identity:
        raise InputError(work, "--resume: these shards were made with another configuration or input; rerun without --resume")
    write_json(identity, stamp)

    shards = work / "shards"
    episodes = partition_episodes(frames)
    pending = [(e, rows) for e, rows in anchor_groups(anchors) if not (shards / f"episode_{e:06d}.parquet").exists()]
    t_replay = time.perf_counter()
    _label_shards(pending, episodes, shards, cfg)
    replay_s = time.perf_counter() - t_replay
    labelled_now = sum(rows.height for _, rows in pending)

    labels = pl.concat([pl.read_parquet(p) for p in sorted(shards.glob("episode_*.parquet"))]) if anchors.height else None
    table = _assemble(labels, compute_features(frames, h1, **feature_args))
    audit = _audit(rep, episodes, anchors, cfg) if cfg.audit else None
    write_parquet(table.to_arrow(), out, {"cerevla.provenance": json.dumps({**_provenance(frames_path, cfg), "frames": identity["frames"]})})
    shutil.rmtree(work)
    counts = {str(k): int((table["label"] == k).sum()) for k in (-1, 0, 1)}
    n_episodes = int(anchors["episode_index"].n_unique())
    return {
        "out": str(out), "anchors": table.height, "labels": counts, "episodes": n_episodes,
        "resumed_episodes": n_episodes - len(pending),
        "anchors_per_s": round(labelled_now / replay_s, 1) if labelled_now else None,
        "audit": audit, "kernel": rep.kernel, "threads": cfg.threads, "workers": cfg.workers, "executor": cfg.executor,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def _assemble(labels: pl.DataFrame | None, feats: pl.DataFrame) -> pl.DataFrame:
    schema = pl.from_arrow(pa.schema(list(LABEL_KEYS.items())).empty_table()).schema
    labels = pl.DataFrame(schema=schema) if labels is None else labels.cast(schema)
    joined = labels.join(feats, on=["episode_index", "frame_index"], how="left")
    return joined.sort("episode_index", "frame_index").select(*LABEL_KEYS, *FEATURE_NAMES)


def _provenance(frames_path: Path, cfg: JobConfig) -> dict:
    meta = pq.read_schema(frames_path).metadata or {}
    source = {k.decode(): v.decode() for k, v in meta.items() if k.decode().startswith("cerevla")}
    # the episode seeds the anchors come from: a later stage refuses artifacts on overlapping seeds
    return {"package": f"cerevla {__version__}", "config": cfg.identity(), "source": source,
            "seeds": frames_seeds(frames_path)}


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
