"""Typed configuration of `cerevla-deploy run`, parsed with draccus (LeRobot's flag style).

    cerevla-deploy run --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.id=my_arm \
        --policy.path=DIR --residual.type=frr --residual.path=DIR --h5=DIR/h5.json --mode=cerevla
    cerevla-deploy run --robot.type=sim --policy.type=scripted --residual.type=noisy_expert \
        --h5=DIR/h5.json --mode=cerevla --realtime=false --max_ticks=600

Dotted flags set nested fields; `--robot.type=`, `--policy.type=` and `--residual.type=` pick a
registered choice (defaults: sim, scripted, none), `null` sets None. Semantic checks (a stand-in
residual needs the twin, cerevla needs an H5 artifact, ...) live in `DeployConfig.validate`,
which raises `InputError` (one line, exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import draccus

from cerevla_data.config.parse import CommandConfig, parse
from cerevla_data.config.sections import (LEGACY, Choice, GovernorSection, NoResidualConfig, PerceptionSection, Planning,
                                          ResidualConfig)
from cerevla_data.errors import InputError
from cerevla_data.labels.features import TIME_LIMIT_TICKS
from cerevla_data.runtime.modes import MODES, ExecutionMode, get_mode
from cerevla_data.runtime.planners import check_models
from cerevla_data.runtime.safety import GRIPPER_MAX_STEP, MAX_STEP
from cerevla_data.sim.policies.nominal import NominalConfig
from cerevla_data.sim.scene import SceneConfig
from cerevla_data.sim.tasks import DEFAULT_TASK
from cerevla_data.sim.units import ROBOT_TYPE
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE


# ----------------------------------------------------------------------------------------- robot
@dataclass
class RobotConfig(Choice, draccus.ChoiceRegistry):
    """`--robot.type=sim | so101_follower`."""

    DEFAULT = "sim"


@RobotConfig.register_subclass("sim")
@dataclass
class SimRobotConfig(RobotConfig):
    """The MuJoCo SO-101 twin (`cerevla_data.sim.twin.Twin`): one seeded episode per run."""

    stop_on_success: bool = True
    image_size: list[int] = field(default_factory=lambda: list(DEFAULT_IMAGE_SIZE))  # width, height


@RobotConfig.register_subclass("so101_follower")
@dataclass
class SO101RobotConfig(RobotConfig):
    """LeRobot's own `SO101Follower` (`lerobot.robots.so_follower`); fields mirror `SO101FollowerConfig`."""

    port: str = "/dev/ttyACM0"
    id: str | None = None  # calibration file name (as `lerobot-calibrate --robot.id`)
    calibration_dir: str | None = None
    # False (the twin's units): arm [-100, 100]. True: arm in degrees (what LeRobot 0.6 defaults to).
    use_degrees: bool = False
    disable_torque_on_disconnect: bool = True
    # LeRobot's own per-send clip (an extra bus read per tick); cerevla's safety layer clips anyway.
    max_relative_target: float | None = None
    num_read_retries: int = 2
    # eef_pos from the twin's MJCF forward kinematics (use_degrees=False only): FRR reads it
    forward_kinematics: bool = True
    # LeRobot camera configs, e.g. '{front: {type: opencv, index_or_path: 0, width: 640, height: 480, fps: 30}}'
    cameras: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------- models
@dataclass
class PolicyConfig(Choice, draccus.ChoiceRegistry):
    """The nominal chunk source: `--policy.type=scripted | expert | lerobot` (implied by --policy.path)."""

    DEFAULT = "scripted"

    replan_every: int = NominalConfig.replan_every  # R: ticks between chunk requests


@PolicyConfig.register_subclass("scripted")
@dataclass
class ScriptedPolicyConfig(PolicyConfig):
    """The twin's scripted "VLA" stand-in (`cerevla_data.sim.policies.ScriptedNominal`)."""

    imperfection: float = NominalConfig.imperfection  # scales its perception error


@PolicyConfig.register_subclass("expert")
@dataclass
class ExpertPolicyConfig(PolicyConfig):
    """The twin's privileged expert: a reference, never a result (reads the simulator's truth)."""


@PolicyConfig.register_subclass("lerobot")
@dataclass
class LeRobotPolicyConfig(PolicyConfig):
    """A LeRobot `save_pretrained` / `lerobot-train` checkpoint folder."""

    path: str | None = None
    device: str = "cpu"
    task: str | None = None  # language instruction for a VLA (default: the twin task's)
    use_amp: bool = False


# ---------------------------------------------------------------------------------------- safety
@dataclass
class SafetyConfig:
    """Applied to every command on every robot, after the governor (`cerevla_data.runtime.safety`)."""

    max_step: float = MAX_STEP  # arm joints: |goal - present| per tick, follower units
    gripper_max_step: float = GRIPPER_MAX_STEP
    # Per-joint overrides (6 values, follower units); must lie inside the follower's range.
    low: list[float] | None = None
    high: list[float] | None = None
    policy_deadline_s: float = 0.5  # a chunk / residual call slower than this stops the arm
    warmup_deadline_s: float = 60.0  # each warm-up model call before tick 0
    warmup_calls: int = 2  # model calls on the initial observation before tick 0 (the arm holds)


@dataclass
class LogConfig:
    dir: str = "runs"
    name: str | None = None  # default: <robot>-<mode>-<UTC time>
    queue_size: int = 4096  # ticks buffered for the background MCAP writer (full: drop and count)
    enabled: bool = True


def _robot_perception(value: str) -> list[str]:
    """An old `--robot.perception`: a source on the twin, a perception config file on the arm."""
    kind = value.partition(":")[0]
    return [f"--perception.source={value}" if value in ("truth", "estimator") or kind == "error_model"
            else f"--perception.config={value}"]


@dataclass(kw_only=True)
class DeployConfig(Planning, CommandConfig):
    robot: RobotConfig = field(default_factory=SimRobotConfig)
    task: str = DEFAULT_TASK  # the twin's task (and a VLA's default instruction)
    seed: int = 0  # the twin's episode seed (initial orange position, nominal and residual noise)
    # the robot's view of the orange: on the twin `--perception.source` (estimator: its rendered cameras,
    # truth: the simulator's, a named stand-in, error_model:FILE); on the arm `--perception.config`
    # (`cerevla-deploy calibrate-camera --out`: the estimator on its cameras)
    perception: PerceptionSection = field(default_factory=PerceptionSection)
    policy: PolicyConfig = field(default_factory=ScriptedPolicyConfig)
    residual: ResidualConfig = field(default_factory=NoResidualConfig)
    governor: GovernorSection = field(default_factory=GovernorSection)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    log: LogConfig = field(default_factory=LogConfig)
    mode: str = "base"  # an execution mode of cerevla_data.runtime.modes (base, frr, cerevla, vla_corrector, future_rtc@4, ...)
    h5: str | None = None  # H5 artifact (`cerevla-models fit-h5` -> DIR/h5.json)
    fps: float = SceneConfig.control_hz
    max_ticks: int = TIME_LIMIT_TICKS
    realtime: bool = True  # pace to fps with monotonic deadlines; false: as fast as possible (twin)
    # CPU threads of numpy's BLAS (threadpoolctl) and torch's intra-op pool for the run. 1 keeps
    # small per-tick models from oversubscribing the cores (measured on a loaded 2-core box: FRR
    # calls 2-9 ms with 1 thread, up to 500 ms with 2). Raise it for a big policy on CPU; 0: leave.
    threads: int = 1

    LEGACY = {**LEGACY["governor"], "robot.perception": _robot_perception, "robot.task": lambda v: [f"--task={v}"],
              "robot.seed": lambda v: [f"--seed={v}"],
              "residual.type": lambda v: ["--residual.type=noisy_expert"] if v == "stand_in" else None}

    @property
    def execution_mode(self) -> ExecutionMode:
        return get_mode(self.mode).configured(self.planning)

    @property
    def uses_evaluator(self) -> bool:
        # cerevla decides with it; frr_mod runs it in shadow when given (evidence logged, never applied)
        m = self.execution_mode
        return m.governed or (m.shadow and self.h5 is not None)

    @property
    def is_sim(self) -> bool:
        return isinstance(self.robot, SimRobotConfig)

    def validate(self) -> "DeployConfig":
        if self.mode.partition("@")[0] not in MODES:
            raise InputError(None, f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise InputError(None, f"--fps must be positive, got {self.fps}")
        if self.max_ticks < 1:
            raise InputError(None, f"--max_ticks must be at least 1, got {self.max_ticks}")
        m = self.execution_mode
        if m.policy is not None and self.policy.type != m.policy:
            # a mode that names its policy (expert) runs it; only the default nominal gives way to it
            if self.policy.type != PolicyConfig.default_choice_name():
                raise InputError(None, f"--mode={self.mode} runs the {m.policy} policy; drop --policy.type={self.policy.type}")
            self.policy = ExpertPolicyConfig(replan_every=self.policy.replan_every)
        self._validate_policy()
        self._validate_residual()
        self._validate_planning()
        if m.governed and not self.h5:
            raise InputError(None, f"--mode={self.mode} needs an H5 artifact: --h5=DIR/h5.json")
        if self.h5 and not Path(self.h5).is_file():
            raise InputError(self.h5, "no such file")
        self._validate_safety()
        if self.is_sim:
            self.perception.check()
            if len(self.robot.image_size) != 2 or min(self.robot.image_size) < 16:
                raise InputError(None, f"--robot.image_size must be [width, height] of at least 16, got {self.robot.image_size}")
        elif self.perception.config is not None and not Path(self.perception.config).is_file():
            raise InputError(self.perception.config, "no such perception config (write one with `cerevla-deploy calibrate-camera`)")
        if self.threads < 0:
            raise InputError(None, f"--threads must be 0 (leave) or positive, got {self.threads}")
        if self.log.queue_size < 1:
            raise InputError(None, f"--log.queue_size must be at least 1, got {self.log.queue_size}")
        return self

    def _validate_policy(self) -> None:
        p = self.policy
        if p.replan_every < 1:
            raise InputError(None, f"--policy.replan_every must be at least 1, got {p.replan_every}")
        if p.type in ("scripted", "expert") and not self.is_sim:
            raise InputError(None, f"--policy.type={p.type} drives the twin only; give --policy.path=DIR on a real robot")
        if p.type == "lerobot":
            if not p.path:
                raise InputError(None, "--policy.type=lerobot needs --policy.path=DIR")
            if not Path(p.path).is_dir():
                raise InputError(p.path, "policy folder not found")

    def _validate_residual(self) -> None:
        r = self.residual
        if not self.execution_mode.residual:
            return
        if r.type == "none":
            raise InputError(None, f"--mode={self.mode} needs a residual: --residual.type=frr --residual.path=DIR "
                                   "(or the twin's stand-in, --residual.type=noisy_expert)")
        if r.type == "noisy_expert" and not self.is_sim:
            raise InputError(None, "--residual.type=noisy_expert needs the twin's privileged expert; "
                                   "use --residual.type=frr on a real robot")
        if r.type == "frr":
            if not r.path:
                raise InputError(None, "--residual.type=frr needs --residual.path=DIR")
            if not Path(r.path).exists():
                raise InputError(r.path, "FRR checkpoint not found")

    def _validate_planning(self) -> None:
        m, r = self.execution_mode, self.policy.replan_every
        if m.delay is not None and not 0 <= m.delay <= r:
            raise InputError(None, f"--mode={self.mode}: the delay must lie in 0..R = {r} ticks, got {m.delay}")
        check_models(m, self.planning, robot_type=ROBOT_TYPE)  # the twin and the arm are SO-101s

    def _validate_safety(self) -> None:
        s = self.safety
        for name in ("max_step", "gripper_max_step", "policy_deadline_s", "warmup_deadline_s"):
            v = getattr(s, name)
            if not (math.isfinite(v) and v > 0):
                raise InputError(None, f"--safety.{name} must be positive and finite, got {v}")
        if s.warmup_calls < 0:
            raise InputError(None, f"--safety.warmup_calls must be 0 or more, got {s.warmup_calls}")
        for name in ("low", "high"):
            v = getattr(s, name)
            if v is not None and (len(v) != 6 or not all(math.isfinite(x) for x in v)):
                raise InputError(None, f"--safety.{name} must be 6 finite values, got {v}")


def parse_config(args: list[str]) -> DeployConfig:
    """`cerevla-deploy run`'s flags -> a validated DeployConfig (InputError: one line, exit 2)."""
    return parse(DeployConfig, args, "cerevla-deploy", "cerevla-deploy run")
