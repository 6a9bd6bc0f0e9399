"""`cerevla-data anchors frames.parquet --out anchors.parquet`: the ticks worth labelling."""

from __future__ import annotations

from pathlib import Path

from cerevla_data.atomic import write_parquet
from cerevla_data.cli.runner import add_common
from cerevla_data.labels.anchors import LIBERO_MIN_CORRECTION, AnchorConfig, select_anchors
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.tables_io import read_table


def add_anchor_flags(p) -> None:
    d = AnchorConfig()
    p.add_argument("--k", type=int, default=d.k, help="prefix length K (ticks)")
    p.add_argument("--min_correction", type=float, default=None,
                   help=f"smallest ||a_native - a_nominal||_2 that makes an anchor, in action units (default "
                        f"{d.min_correction} follower units on the twin, {LIBERO_MIN_CORRECTION} on LIBERO's OSC actions)")
    p.add_argument("--stride", type=int, default=d.stride, help="keep every n-th candidate")
    p.add_argument("--per_episode", type=int, default=None, help="at most this many anchors per episode (stratified by stage)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the per-episode sampling")


def anchor_config(args) -> AnchorConfig:
    task = getattr(args, "task", None)
    default = LIBERO_MIN_CORRECTION if task and is_libero_name(task) else AnchorConfig().min_correction
    return AnchorConfig(k=args.k, min_correction=default if args.min_correction is None else args.min_correction,
                        stride=args.stride, per_episode=args.per_episode, seed=args.seed)


def register(sub) -> None:
    p = sub.add_parser("anchors", help="select anchors (ticks with a nontrivial native correction)")
    p.add_argument("frames", type=Path, help="frames.parquet")
    p.add_argument("--out", type=Path, required=True)
    add_anchor_flags(p)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> dict:
    frames = read_table(args.frames)
    anchors = select_anchors(frames, anchor_config(args), str(args.frames))
    write_parquet(anchors.to_arrow(), args.out)
    per_stage = {str(s): int(n) for s, n in anchors.group_by("stage").len().sort("stage").iter_rows()}
    if not args.json:
        print(f"wrote {args.out}: {anchors.height} anchors in {anchors['episode_index'].n_unique()} episodes; by stage {per_stage}")
    return {"out": str(args.out), "anchors": anchors.height, "by_stage": per_stage}
