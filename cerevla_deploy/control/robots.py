"""A small robot interface for the deploy loop, over the twin or LeRobot's own SO-101 follower.

    robot.connect(); obs = robot.get_observation(); sent = robot.send_action(goal); robot.disconnect()

Goals and states are (6,) arrays in the follower's order and units (`shoulder_pan.pos` ...
`gripper.pos`; arm [-100, 100], gripper [0, 100] with `use_degrees=False`). Any exception
from `get_observation` / `send_action` means the bus is gone: the loop stops safely.
"""

from __future__ import annotations

import abc
import sys

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.perception.config import read_config
from cerevla_data.perception.monitor import CalibrationMonitor
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.tracking import OrangeTracker
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.tasks import DEFAULT_TASK, make_task
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import ACTION_NAMES, JointUnits
from cerevla_data.sim.view import DEFAULT_IMAGE_SIZE, TwinView
from cerevla_deploy.control.configuration_deploy import SO101RobotConfig, SimRobotConfig

MOTORS = tuple(name.removesuffix(".pos") for name in ACTION_NAMES)


class Robot(abc.ABC):
    name: str = "robot"
    is_sim: bool = False
    use_degrees: bool = False

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def get_observation(self) -> RobotObs: ...

    @abc.abstractmethod
    def send_action(self, goal: np.ndarray) -> np.ndarray:
        """Send goal positions; returns what was actually sent."""

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    def is_success(self) -> bool | None:
        return None

    def time_up(self) -> bool:
        return False


class SimRobot(Robot):
    """The MuJoCo twin as a robot: `send_action` steps it one control tick (1/30 s)."""

    name = "sim"
    is_sim = True

    def __init__(self, twin=None, seed: int = 0, task: str = DEFAULT_TASK, perception: str = "truth",
                 image_size: tuple[int, int] | None = None):
        self.twin = twin if twin is not None else Twin(task)
        self.view = TwinView(self.twin, perception, image_size or DEFAULT_IMAGE_SIZE)
        self.seed = seed
        self._obs = None
        self.connected = False

    def connect(self) -> None:
        self._obs = self.twin.reset(self.seed)
        self.view.reset(self.seed)
        self.connected = True

    def get_observation(self) -> RobotObs:
        return self.view(self._obs)

    @property
    def render_ms(self) -> list[float]:
        """Wall ms per tick spent rendering the cameras (empty unless perception renders them)."""
        return self.view.render_ms

    def send_action(self, goal: np.ndarray) -> np.ndarray:
        goal = np.asarray(goal, dtype=np.float64)
        self._obs = self.twin.step(goal)
        return goal

    def disconnect(self) -> None:
        self.connected = False

    def is_success(self) -> bool:
        return bool(self.twin.is_success())

    def time_up(self) -> bool:
        return bool(self.twin.time_up())


class LeRobotFollower(Robot):
    """LeRobot's `SO101Follower` (or any LeRobot robot with the six `<motor>.pos` features).

    `connect()` never runs LeRobot's interactive calibration: an arm without a matching
    calibration file is an error (run `lerobot-calibrate` first). `disconnect()` is LeRobot's,
    which disables torque when `disable_torque_on_disconnect` (the default) is set.

    With an `OrangeEstimator` (`--perception.config=CONFIG.json`), every observation runs it on the
    robot's camera frames (LeRobot returns them under the camera names): the perceived orange and
    the configured basket goal fill `env_state`, the perceived stage and grasp `stage` and `held`,
    and the estimate's features `perception`. Without it those stay None and the governor's
    fail-closed rule vetoes every correction. A `CalibrationMonitor` watches the cameras agree
    with their calibration; once they do not, every estimate is unknown (fail-closed) and the
    observation's `notice` says why.
    """

    name = "so101_follower"

    def __init__(self, robot, forward_kinematics: bool = False, estimator=None):
        self.robot = robot
        self.use_degrees = bool(getattr(getattr(robot, "config", None), "use_degrees", False))
        missing = [k for k in ACTION_NAMES if k not in robot.action_features]
        if missing:
            raise InputError(None, f"robot {robot} lacks action feature(s) {', '.join(missing)}")
        self._fk = None
        if forward_kinematics and not self.use_degrees:
            self._fk = _TwinKinematics()
        if estimator is not None and self.use_degrees:
            raise InputError(None, "--perception.config needs --robot.use_degrees=false (the twin's calibration ranges)")
        self.estimator = estimator
        self.monitor = None if estimator is None else CalibrationMonitor(estimator.config)
        self.tracker = None if estimator is None else OrangeTracker(estimator)  # continuity over the run

    @classmethod
    def from_config(cls, cfg, perception: str | None = None) -> "LeRobotFollower":
        """From a `SO101RobotConfig` and a perception config file; builds LeRobot's own config and robot."""
        from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig

        cameras = {}
        if cfg.cameras:
            import importlib

            import draccus
            from lerobot.cameras import CameraConfig

            for kind in ("opencv", "realsense", "reachy2_camera", "zmq"):  # register the camera types
                try:
                    importlib.import_module(f"lerobot.cameras.{kind}.configuration_{kind}")
                except ImportError:
                    pass

            try:
                cameras = {k: draccus.decode(CameraConfig, v) for k, v in dict(cfg.cameras).items()}
            except Exception as err:
                raise InputError(None, f"--robot.cameras: {' '.join(str(err).split())}") from None
        kwargs = dict(
            port=cfg.port, id=cfg.id, use_degrees=cfg.use_degrees, cameras=cameras,
            disable_torque_on_disconnect=cfg.disable_torque_on_disconnect,
            max_relative_target=cfg.max_relative_target, num_read_retries=cfg.num_read_retries,
        )
        if cfg.calibration_dir:
            from pathlib import Path

            kwargs["calibration_dir"] = Path(cfg.calibration_dir)
        estimator = _estimator(perception, cameras) if perception else None
        return cls(SO101Follower(SO101FollowerConfig(**kwargs)), forward_kinematics=cfg.forward_kinematics,
                   estimator=estimator)

    def connect(self) -> None:
        self.robot.connect(calibrate=False)
        if not self.robot.is_calibrated:
            self.disconnect()
            raise InputError(getattr(self.robot, "calibration_fpath", None),
                             "arm not calibrated for this id: run `lerobot-calibrate --robot.type=so101_follower "
                             "--robot.port=... --robot.id=...` first")
        if self.monitor is not None and not self.monitor.checks:
            print("perception: one camera, so its calibration is not checked while running (re-check it with "
                  "`cerevla-deploy calibrate-camera --check=CONFIG`)", file=sys.stderr)

    def get_observation(self) -> RobotObs:
        raw = self.robot.get_observation()
        state = np.array([raw[k] for k in ACTION_NAMES], dtype=np.float64)
        finite = bool(np.all(np.isfinite(state)))
        eef = self._fk(state) if self._fk is not None and finite else None
        if self.estimator is None or not finite:
            return RobotObs(state, raw, eef_pos=eef)
        est, notice = self.monitor.checked(self.tracker.estimate(raw, state))
        return RobotObs(state, raw, eef, self.estimator.env_state(est), self.estimator.stage(est), est.held,
                        est.features(), notice=notice)

    def send_action(self, goal: np.ndarray) -> np.ndarray:
        sent = self.robot.send_action({k: float(v) for k, v in zip(ACTION_NAMES, goal)})
        return np.array([sent.get(k, np.nan) for k in ACTION_NAMES], dtype=np.float64)

    def disconnect(self) -> None:
        if self.robot.is_connected:
            self.robot.disconnect()


def _estimator(path: str, cameras: dict):
    """The orange estimator of a perception config whose cameras the robot has, at their size."""
    config = read_config(path)
    for name, calib in config.cameras.items():
        cam = cameras.get(name)
        if cam is None:
            raise InputError(path, f"camera {name!r} of the perception config is not in --robot.cameras "
                                   f"({', '.join(cameras) or 'none configured'})")
        size = (getattr(cam, "width", None), getattr(cam, "height", None))
        if None not in size and size != (calib.width, calib.height):
            raise InputError(path, f"camera {name!r} is calibrated at {calib.width}x{calib.height}, "
                                   f"--robot.cameras gives {size[0]}x{size[1]}")
    return OrangeEstimator(config)


class _TwinKinematics:
    """Grasp point (m) of a follower-units joint reading, from the twin's MJCF (same calibration
    ranges as LeRobot's `RANGE_M100_100`); ~10 us per call on a scratch MjData."""

    def __init__(self, task: str = DEFAULT_TASK):
        model = build_model(make_task(task).scene)
        self.kin, self.units = Kinematics(model), JointUnits.from_model(model)

    def __call__(self, state: np.ndarray) -> np.ndarray:
        return self.kin.grasp_point(self.units.to_radians(state))


def make_robot(cfg) -> Robot:
    """The robot of a `DeployConfig`: its `robot` section, task, seed and perception."""
    if isinstance(cfg.robot, SimRobotConfig):
        try:
            return SimRobot(seed=cfg.seed, task=cfg.task, perception=cfg.perception.source,
                            image_size=tuple(cfg.robot.image_size))
        except (KeyError, ValueError) as err:
            raise InputError(None, f"--task: {err}") from None
    if isinstance(cfg.robot, SO101RobotConfig):
        return LeRobotFollower.from_config(cfg.robot, cfg.perception.config)
    raise InputError(None, f"unknown robot config {type(cfg.robot).__name__}")
