"""`cerevla-data calibrate-error-model`: fit the estimator's error model on rendered twin episodes
-> error_model.json (the perception source `error_model:FILE`).

Runs seeded twin episodes (seeds S..S+N-1 under each mode: by default expert, base and frr with
the noisy_expert stand-in; name the modes the model will stand in for, e.g. `--modes
expert,base,frr_mod,cerevla --residual.type=frr --residual.path=DIR --h5 H5
--governor.thresholds FILE`) with the orange estimator on rendered front and wrist frames,
records per tick its camera estimates beside their ray-cast emulation, and fits the error model
(misses, errors, held-test disagreements per camera and situation class). Writes JSON
atomically. Needs GL and the `perception` extra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cerevla_data.config.parse import CommandConfig
from cerevla_data.config.sections import LEGACY, Executor, GovernorSection, ResidualConfig, image_size_flags
from cerevla_data.errors import InputError
from cerevla_data.rollout.error_calibration import DEFAULT_MODES, RESIDUAL, calibrate
from cerevla_data.runtime.modes import COLLECT_MODES
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE


@dataclass(kw_only=True)
class CalibrateErrorModelConfig(Executor, CommandConfig):
    out: Path  # error model JSON to write
    episodes: int = 10  # episodes per mode
    seed: int = 0  # seed of the first episode
    modes: tuple[str, ...] = DEFAULT_MODES  # execution modes to run (the governed ones need --h5)
    residual: ResidualConfig = field(default_factory=ResidualConfig.get_choice_class(RESIDUAL))  # of the frr modes
    h5: str | None = None  # h5.json (or its folder) governing the governed modes
    governor: GovernorSection = field(default_factory=GovernorSection)  # the governed modes' thresholds file
    image_size: list[int] = field(default_factory=lambda: list(DEFAULT_IMAGE_SIZE))  # what the estimator sees
    records: Path | None = None  # also write the per-tick measurements (rendered beside emulated, Parquet)
    resume: bool = False  # keep the episodes an interrupted run finished

    LEGACY = {**LEGACY["residual"], **LEGACY["governor"], "image_size": image_size_flags("image_size")}

    def validate(self) -> "CalibrateErrorModelConfig":
        self.check_executor()
        unknown = [m for m in self.modes if m not in COLLECT_MODES]
        if unknown or not self.modes:
            raise InputError(None, f"unknown mode(s) {', '.join(unknown) or '(none)'}; known: {', '.join(COLLECT_MODES)}")
        return self


CONFIG = CalibrateErrorModelConfig


def handle(args: CalibrateErrorModelConfig) -> dict[str, Any]:
    s = calibrate(args.episodes, args.seed, args.out, args.modes, tuple(args.image_size), args.resume, args.records,
                  args.residual.spec, args.h5, args.governor.thresholds, args.workers, args.executor, args.address)
    if not args.json:
        print(f"wrote {s['out']}: {s['episodes']} episodes, {s['ticks']} ticks ({', '.join(s['modes'])}); rendered "
              f"estimator median {s['rendered_median_err_mm']} mm, p95 {s['rendered_p95_err_mm']} mm, miss "
              f"{s['rendered_miss_rate']:.1%}; emulation held agreement {s['emulation_held_agreement']:.1%} "
              f"({s['seconds']:.0f} s)")
    return s
