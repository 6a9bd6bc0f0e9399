"""`cerevla-data twin-check`: restore exactness and step rates of the SO-101 twin."""

from __future__ import annotations

from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.execution.modes import SOURCE_MODES
from cerevla_data.sim.tasks import TASKS


def register(sub) -> None:
    p = sub.add_parser("twin-check", help="check exact save/restore of the twin and measure its speed")
    p.add_argument("--task", default="so101_orange_basket", help=f"one of: {', '.join(TASKS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--anchors", type=int, default=8, help="random anchors to check")
    p.add_argument("--k", type=int, default=5, help="ticks replayed from each anchor")
    p.add_argument("--mode", default="frr", choices=SOURCE_MODES)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> dict:
    from cerevla_data.sim.twin_check import twin_check

    if args.task not in TASKS:
        raise InputError(None, f"unknown task {args.task!r}; known: {', '.join(TASKS)}")
    out = twin_check(seed=args.seed, anchors=args.anchors, k=args.k, mode=args.mode, task=args.task)
    if not args.json:
        verdict = "exact" if out["exact"] else "NOT EXACT"
        print(f"restore: max |diff| {out['max_abs_diff_restore']:.3g}; replay from start: "
              f"{out['max_abs_diff_replay_from_start']:.3g} over {out['anchors']} anchors -> {verdict}")
        print(f"physics {out['physics_steps_per_s']:,} steps/s; control {out['control_ticks_per_s']:,} ticks/s "
              f"({out['substeps_per_tick']} substeps); restore {out['restore_us']} us")
    if not out["exact"]:
        raise InputError(None, "twin is not exact: restored and replayed states differ")
    return out
