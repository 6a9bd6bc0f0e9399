"""The twin's cameras in conditions nobody tuned for: what a real table does to perception.

`PerturbedCameras` renders the twin like `TwinCameras`, and can (for robustness benchmarks and
tests; the physics never changes):
- move a camera after calibration (`move_camera`: a shift along, and a turn about, the camera's
  own axes), while `calibrations()` keeps what was true before, as a calibration file would;
- put orange-coloured look-alikes on the table (`lookalikes`: boxes and balls, posed with
  `place_lookalike`; parked under the table otherwise);
- change the orange's drawn size (`set_orange_radius`) and the light (`set_light`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.perception.calibration import CameraCalibration
from cerevla_data.sim.render.cameras import MJ_TO_CV, TwinCameras
from cerevla_data.sim.render.model import cached_compile, render_spec

PARKED = (0.0, 0.0, -0.5)  # under the table: in no camera's view


@dataclass
class PerturbedCameras(TwinCameras):
    # (shape, size): ("box", half side) or ("sphere", radius), m; all in the orange's material.
    lookalikes: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        super().__post_init__()
        self._calibrations = {c: super(PerturbedCameras, self).calibration(c) for c in self.cameras}
        self._cam0 = (self.model.cam_pos.copy(), self.model.cam_quat.copy())
        self._light0 = (self.model.light_diffuse.copy(), self.model.vis.headlight.ambient.copy(),
                        self.model.vis.headlight.diffuse.copy())
        self._radius0 = float(self.model.geom_size[self._orange, 0])
        for i in range(len(self.lookalikes)):
            self.place_lookalike(i, PARKED)

    def _build_model(self) -> mujoco.MjModel:
        def spec_fn() -> mujoco.MjSpec:
            spec = render_spec(self.scene, self.model_cfg)
            for i, (shape, size) in enumerate(self.lookalikes):
                kind = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}[shape]
                body = spec.worldbody.add_body(name=f"lookalike{i}", mocap=True, pos=PARKED)
                body.add_geom(type=kind, size=[size] * 3, material="orange_skin", contype=0, conaffinity=0)
            return spec

        return cached_compile(spec_fn, self.scene, self.model_cfg, extra=repr(self.lookalikes).encode())

    def calibration(self, camera: str) -> CameraCalibration:
        """The calibration taken before any perturbation."""
        return self._calibrations[camera]

    # -- perturbations --------------------------------------------------------------------
    def reset_perturbations(self) -> None:
        self.model.cam_pos[:], self.model.cam_quat[:] = self._cam0
        self.model.light_diffuse[:] = self._light0[0]
        self.model.vis.headlight.ambient[:], self.model.vis.headlight.diffuse[:] = self._light0[1:]
        self.set_orange_radius(self._radius0)
        for i in range(len(self.lookalikes)):
            self.place_lookalike(i, PARKED)

    def move_camera(self, camera: str, shift=(0.0, 0.0, 0.0), turn=(0.0, 0.0, 0.0)) -> None:
        """Shift (m) and turn (axis * angle, rad) the camera along / about its own OpenCV axes (x
        right, y down, z forward), from where it was calibrated."""
        cam = self.model.camera(camera).id
        pos0, quat0 = self._cam0[0][cam], self._cam0[1][cam]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat0)
        cv_axes = rot.reshape(3, 3) @ MJ_TO_CV  # the camera's OpenCV axes in its body's frame
        self.model.cam_pos[cam] = pos0 + cv_axes @ np.asarray(shift, float)
        turn_mj = MJ_TO_CV @ np.asarray(turn, float)  # the same turn in MuJoCo's camera axes
        angle = float(np.linalg.norm(turn_mj))
        dq = np.array([1.0, 0, 0, 0])
        if angle > 0:
            mujoco.mju_axisAngle2Quat(dq, turn_mj / angle, angle)
        mujoco.mju_mulQuat(self.model.cam_quat[cam], quat0, dq)

    def place_lookalike(self, i: int, pos, yaw: float = 0.0) -> None:
        body = self.model.body(f"lookalike{i}").mocapid[0]
        self.data.mocap_pos[body] = pos
        mujoco.mju_axisAngle2Quat(self.data.mocap_quat[body], np.array([0.0, 0, 1]), yaw)

    def set_orange_radius(self, radius: float) -> None:
        self.model.geom_size[self._orange, 0] = radius
        self.model.geom_rbound[self._orange] = radius

    def set_light(self, scale: float) -> None:
        """Every light and the headlight `scale` times as bright (a dimmer or brighter room)."""
        self.model.light_diffuse[:] = self._light0[0] * scale
        self.model.vis.headlight.ambient[:] = self._light0[1] * scale
        self.model.vis.headlight.diffuse[:] = self._light0[2] * scale
