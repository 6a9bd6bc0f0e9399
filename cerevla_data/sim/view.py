"""The robot's view of the twin: what an SO-101 with its cameras would know at a tick.

Joints and the grasp point (forward kinematics) are what the arm has. The object comes from the
perception source:
- `estimator`: the orange estimator (`cerevla_data.perception`) on the twin's rendered front
  and wrist frames, with the twin's own camera calibrations: what the arm will have, the
  continuity tracker and the calibration monitor included (`cerevla_data.perception.tracking`,
  `.monitor`: once the cameras disagree with their calibration the object is unknown and
  `RobotObs.notice` says why);
- `truth`: the simulator's object position and grasp contact, a privileged stand-in for fast
  state-only work that every table using it names;
- `error_model:FILE`: no rendering: ray casts of the cameras' views through the estimator's own
  steps plus the estimator's errors sampled from a calibrated model (`cerevla-data
  calibrate-error-model`; `cerevla_data.sim.error_view`), a stand-in every table names.
The twin's true observation rides along in `RobotObs.sim` for the expert and named stand-ins.
"""

from __future__ import annotations

import time

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.perception.monitor import CalibrationMonitor
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.tracking import OrangeTracker
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.runtime.observation import RobotObs, perceived
from cerevla_data.sim.error_view import ErrorModelView
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.twin import Observation, Twin

PERCEPTION_SOURCES = ("truth", "estimator", "error_model:FILE")
PERCEPTION_DEFAULT = "estimator"  # what the arm will have; `truth` and `error_model` only by name
ERROR_MODEL = "error_model"
DEFAULT_IMAGE_SIZE = (320, 240)  # (width, height) rendered per camera for live perception


def _unknown(source: str) -> str | None:
    """Why `source` names no perception source, or None."""
    kind, _, path = source.partition(":")
    if source in PERCEPTION_SOURCES[:2] or (kind == ERROR_MODEL and path):
        return None
    return f"unknown perception source {source!r}; known: {', '.join(PERCEPTION_SOURCES)}"


def check_source(source: str) -> str:
    """`source` if it names a perception source, else InputError (one line)."""
    if problem := _unknown(source):
        raise InputError(None, problem)
    return source


def perception_kind(source: str | None) -> str | None:
    """What a source stands for in a feature contract: `truth` or `estimator` (an error model of
    the estimator stands in for it)."""
    if source is None:
        return None
    return "estimator" if source.partition(":")[0] == "error_model" else source


class TwinView:
    """`view(observation) -> RobotObs` for one perception source on one twin."""

    def __init__(self, twin: Twin | None = None, source: str = "truth", image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE):
        if problem := _unknown(source):
            raise ValueError(problem)
        kind, _, path = source.partition(":")
        if source != "truth" and twin is None:
            raise ValueError(f"perception source {kind} sees the twin's cameras: give the twin")
        self.twin, self.source, self.image_size = twin, source, tuple(image_size)
        self._cameras = self._estimator = self._tracker = self._monitor = self._model = None
        self.render_ms: list[float] = []  # wall ms per rendered tick of this episode (`estimator` only)
        if kind == ERROR_MODEL:
            self._model = ErrorModelView(twin, path)

    def reset(self, seed: int) -> None:
        """Start an episode: the error model's per-episode seed, the tracker's last place and the
        calibration monitor's sightings (an episode's estimates do not depend on the one before)."""
        self.render_ms.clear()
        if self._model is not None:
            self._model.reset(seed)
        if self._monitor is not None:
            self._tracker.reset()
            self._monitor.reset()

    def __call__(self, o: Observation) -> RobotObs:
        if self.source == "truth":
            return self._truth(o)
        if self._model is not None:
            return self._model(o)
        return self._estimated(o)

    def _truth(self, o: Observation) -> RobotObs:
        orange = o.env_state[:3].astype(np.float32)
        perception = np.concatenate([orange, [1.0], orange, [1.0], [float(o.grasped)]]).astype(np.float32)
        return RobotObs(o.joints.copy(), o.as_dict(), o.eef_pos.copy(), o.env_state.copy(), int(o.stage),
                        bool(o.grasped), perception, o)

    def _estimated(self, o: Observation) -> RobotObs:
        if self._cameras is None:
            w, h = self.image_size
            self._cameras = TwinCameras(width=w, height=h, scene=self.twin.task.scene)
            self._estimator = OrangeEstimator(twin_perception_config(self._cameras, self.twin.task.scene))
            self._tracker = OrangeTracker(self._estimator)
            self._monitor = CalibrationMonitor(self._estimator.config)  # as on the real arm: fail-closed
        t = time.perf_counter()
        images = self._cameras.render(self.twin.physics.data)
        self.render_ms.append((time.perf_counter() - t) * 1e3)
        est, notice = self._monitor.checked(self._tracker.estimate(images, o.joints))
        return perceived(o, self._estimator, est, images, notice)

    def close(self) -> None:
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None

