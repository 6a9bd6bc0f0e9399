"""`cerevla-data collect`: run the twin (or a LIBERO task) under an execution mode and record a
LeRobot v3.0 dataset, state-only or with camera videos.

Seeded episodes (episode i uses seed S+i) run under one execution mode and are recorded with
LeRobot's own writer; frr / frr_mod run the residual named by `--residual.*` (recorded in
meta/cerevla.json), the governed modes (a round of the label loop) the consequence layer of
`--h5` with `--governor.thresholds`. Needs the `deploy` extra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.config.sections import (LEGACY, Executor, GovernorSection, PerceptionSection, PolicySection,
                                          ResidualConfig, image_size_flags)
from cerevla_data.errors import InputError
from cerevla_data.sim.tasks import DEFAULT_TASK


@dataclass(kw_only=True)
class CollectConfig(Executor, CommandConfig):
    mode: str  # execution mode (base, frequent, frr, frr_mod, expert; the governed ones need --h5)
    episodes: int  # episodes the dataset should hold
    out: Path  # dataset root to write
    task: str = DEFAULT_TASK  # the twin's task, or libero_goal/<task> | libero_10/<task>
    seed: int = 0  # seed of episode 0
    residual: ResidualConfig = field(default_factory=ResidualConfig.get_choice_class("none"))
    # the robot's view of the orange, which the nominal, FRR and the recorded observation.* read
    perception: PerceptionSection = field(default_factory=PerceptionSection)
    h5: str | None = None  # a governed collection: h5.json (or its folder) of the round before
    governor: GovernorSection = field(default_factory=GovernorSection)  # its thresholds file and H1
    resume: bool = False  # continue a dataset collected with the same task, mode and seed up to N episodes
    commit_every: int = 50  # finalize and commit the dataset every K episodes (what a killed run keeps)
    # record these cameras as videos: the twin's front,wrist (rendered at image_size); LIBERO's agentview,eye_in_hand
    cameras: tuple[str, ...] = ()
    # the recorded frames' [width, height]; default: the twin's 640x480, LIBERO's 128x128 (square there)
    image_size: list[int] | None = None
    policy: PolicySection = field(default_factory=PolicySection)  # a LeRobot policy folder as the nominal

    LEGACY = {**LEGACY["residual"], **LEGACY["perception"], **LEGACY["governor"],
              "image_size": image_size_flags("image_size")}

    def validate(self) -> "CollectConfig":
        self.check_executor()
        self.perception.check()
        if self.image_size is not None and (len(self.image_size) != 2 or min(self.image_size) < 16):
            raise InputError(None, f"--image_size must be [width, height] of at least 16, got {self.image_size}")
        return self


CONFIG = CollectConfig


def handle(args: CollectConfig) -> dict[str, Any]:
    from cerevla_data.collect import collect  # keeps `cerevla-data --help` free of the sim import cost

    s = collect(args.task, args.mode, args.episodes, args.seed, args.out, args.resume, args.commit_every,
                args.residual.spec, args.cameras, args.image_size and tuple(args.image_size), args.perception.source,
                args.h5, args.governor.thresholds, args.workers, args.executor, args.address, args.policy.path,
                args.policy.device)
    if not args.json:
        print(f"wrote {s['out']}: {s['episodes']} episodes ({s['new_episodes']} new), {s['frames']} frames, "
              f"success {s['success_rate']:.0%} ({s['mode']}, {s['seconds']:.1f} s, {s['frames_per_s']:.0f} frames/s)")
    return s
