"""`cerevla-data twin-check`: restore exactness and step rates of a simulation backend (the SO-101
twin, or a LIBERO task)."""

from __future__ import annotations

from dataclasses import dataclass

from cerevla_data.config.parse import CommandConfig
from cerevla_data.errors import InputError
from cerevla_data.labels.anchors import HORIZON
from cerevla_data.rollout.twin_check import twin_check
from cerevla_data.runtime.modes import SOURCE_MODES
from cerevla_data.sim.backends import check_task
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.tasks import DEFAULT_TASK


@dataclass(kw_only=True)
class TwinCheckConfig(CommandConfig):
    task: str = DEFAULT_TASK  # the twin's task, or libero_goal/<task> | libero_10/<task>
    seed: int = 0
    anchors: int | None = None  # random anchors to check (twin 8, LIBERO 4)
    k: int = HORIZON  # ticks replayed from each anchor
    mode: str = "frr"  # the mode whose recorded episode is replayed

    def validate(self) -> "TwinCheckConfig":
        if self.mode not in SOURCE_MODES:
            raise InputError(None, f"--mode must be one of {', '.join(SOURCE_MODES)}, got {self.mode!r}")
        return self


CONFIG = TwinCheckConfig


def handle(args: TwinCheckConfig) -> dict:
    check_task(args.task)
    if is_libero_name(args.task):
        from cerevla_data.rollout.libero_check import libero_check  # robosuite (the libero extra): only here

        out = libero_check(args.task, seed=args.seed, anchors=args.anchors or 4, k=args.k, mode=args.mode)
        if not args.json:
            verdict = "exact" if out["exact"] else "NOT EXACT"
            print(f"restore: max |diff| {out['max_abs_diff_restore']:.3g}; replay from start: "
                  f"{out['max_abs_diff_replay_from_start']:.3g}; vs robosuite env.step: "
                  f"{out['max_abs_diff_vs_robosuite_step']:.3g} over {out['anchors']} anchors -> {verdict}")
            print(f"{out['env_steps_per_s']:,} env steps/s (robosuite's env.step: {out['robosuite_steps_per_s']:,}, "
                  f"x{out['speedup_vs_robosuite']}); restore {out['restore_us']} us")
    else:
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
