"""The planning strategies by name and their parameters (one place: `cerevla-eval` flags and the
deploy `DeployConfig` both read these dataclasses' defaults)."""

from __future__ import annotations

from dataclasses import dataclass, field

from cerevla_data.errors import InputError
from cerevla_data.runtime.future_rtc import FutureRTCConfig, FutureRTCPlanner
from cerevla_data.runtime.modes import ExecutionMode
from cerevla_data.runtime.planning import SchedulePlanner, load_model
from cerevla_data.runtime.rtc import RTCConfig, RTCPlanner
from cerevla_data.runtime.vla_corrector import VLACorrectorConfig, VLACorrectorPlanner


@dataclass(frozen=True)
class PlanningConfig:
    """Parameters of the comparison rows of Table I."""

    delay: int = 2  # simulated inference delay of future_rtc and rtc, ticks (1..R); `NAME@D` overrides
    vla_corrector: VLACorrectorConfig = field(default_factory=VLACorrectorConfig)
    future_rtc: FutureRTCConfig = field(default_factory=FutureRTCConfig)
    rtc: RTCConfig = field(default_factory=RTCConfig)


def required_models(mode: ExecutionMode, cfg: PlanningConfig) -> list[tuple[str, str | None]]:
    """(flag, folder) of the learned models a mode needs; the folder is None when not given."""
    if mode.planning.startswith("vla_corrector"):
        return [("vla_corrector.dynamics", cfg.vla_corrector.dynamics)]
    if mode.planning == "future_rtc":
        return [("future_rtc.handoff", cfg.future_rtc.handoff)]
    return []


def check_models(mode: ExecutionMode, cfg: PlanningConfig, flag_prefix: str = "--",
                 robot_type: str | None = None) -> None:
    """InputError (one line) when a mode's model folder is missing, or was trained on another
    robot's frames than `robot_type` (when given); loads each model once."""
    for flag, path in required_models(mode, cfg):
        if not path:
            raise InputError(None, f"mode {mode.name} needs {flag_prefix}{flag}=DIR "
                                   f"(cerevla-models train-{flag.split('.')[1]})")
        trained = load_model(f"{flag.split('.')[1]}:{path}").robot_type
        if robot_type is not None and trained != robot_type:
            raise InputError(path, f"{flag_prefix}{flag}: trained on {trained} frames, but the robot here is {robot_type}")


def make_planner(mode: ExecutionMode, nominal, replan_every: int) -> SchedulePlanner:
    """The strategy of a mode with its parameters (`mode.params`, defaults when unset)."""
    if mode.params is None:
        mode = mode.configured(PlanningConfig())
    cfg, delay = mode.params, mode.delay or 0
    if mode.planning == "schedule":
        return SchedulePlanner(nominal, replan_every, delay)
    if mode.planning == "rtc":
        return RTCPlanner(nominal, replan_every, delay, cfg.rtc)
    if mode.planning == "rtc_handoff":
        return RTCPlanner(nominal, replan_every, delay, RTCConfig(horizon=replan_every))
    if mode.planning in ("vla_corrector", "vla_corrector_ogg"):
        check_models(mode, cfg)
        model = load_model(f"dynamics:{cfg.vla_corrector.dynamics}")
        return VLACorrectorPlanner(nominal, replan_every, cfg.vla_corrector, model, mode.planning.endswith("_ogg"))
    if mode.planning == "future_rtc":
        check_models(mode, cfg)
        return FutureRTCPlanner(nominal, replan_every, delay, load_model(f"handoff:{cfg.future_rtc.handoff}"),
                                mode.oracle)
    raise ValueError(f"mode {mode.name!r}: unknown planning strategy {mode.planning!r}")
