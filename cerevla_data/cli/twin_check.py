"""`cerevla-data twin-check`: restore exactness and step rates of a simulation backend (the SO-101
twin, or a LIBERO task)."""

from __future__ import annotations

from cerevla_data.cli.runner import add_common
from cerevla_data.errors import InputError
from cerevla_data.labels.anchors import HORIZON
from cerevla_data.runtime.modes import SOURCE_MODES
from cerevla_data.sim.backends import check_task, describe_tasks
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.tasks import DEFAULT_TASK


def register(sub) -> None:
    p = sub.add_parser("twin-check", help="check exact save/restore of a simulation backend and measure its speed")
    p.add_argument("--task", default=DEFAULT_TASK, help=f"task: {describe_tasks()}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--anchors", type=int, default=None, help="random anchors to check (twin 8, LIBERO 4)")
    p.add_argument("--k", type=int, default=HORIZON, help="ticks replayed from each anchor")
    p.add_argument("--mode", default="frr", choices=SOURCE_MODES)
    add_common(p)
    p.set_defaults(func=run)


def run(args) -> dict:
    check_task(args.task)
    if is_libero_name(args.task):
        from cerevla_data.rollout.libero_check import libero_check

        out = libero_check(args.task, seed=args.seed, anchors=args.anchors or 4, k=args.k, mode=args.mode)
        if not args.json:
            verdict = "exact" if out["exact"] else "NOT EXACT"
            print(f"restore: max |diff| {out['max_abs_diff_restore']:.3g}; replay from start: "
                  f"{out['max_abs_diff_replay_from_start']:.3g}; vs robosuite env.step: "
                  f"{out['max_abs_diff_vs_robosuite_step']:.3g} over {out['anchors']} anchors -> {verdict}")
            print(f"{out['env_steps_per_s']:,} env steps/s (robosuite's env.step: {out['robosuite_steps_per_s']:,}, "
                  f"x{out['speedup_vs_robosuite']}); restore {out['restore_us']} us")
    else:
        from cerevla_data.rollout.twin_check import twin_check

        out = twin_check(seed=args.seed, anchors=args.anchors or 8, k=args.k, mode=args.mode, task=args.task)
        if not args.json:
            verdict = "exact" if out["exact"] else "NOT EXACT"
            print(f"restore: max |diff| {out['max_abs_diff_restore']:.3g}; replay from start: "
                  f"{out['max_abs_diff_replay_from_start']:.3g} over {out['anchors']} anchors -> {verdict}")
            print(f"physics {out['physics_steps_per_s']:,} steps/s; control {out['control_ticks_per_s']:,} ticks/s "
                  f"({out['substeps_per_tick']} substeps); restore {out['restore_us']} us")
    if not out["exact"]:
        raise InputError(None, f"{args.task} is not exact: restored and replayed states differ")
    return out
