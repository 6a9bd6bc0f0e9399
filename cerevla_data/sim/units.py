"""LeRobot SO-101 follower units <-> MuJoCo joint radians.

LeRobot's follower (default `use_degrees=False`) reports and takes arm joints in [-100, 100]
(the calibrated range, `MotorNormMode.RANGE_M100_100`) and the gripper in [0, 100]
(`RANGE_0_100`). The twin maps those ranges linearly onto the MJCF joint ranges of
`so101_new_calib.xml`, which were made for the same calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from cerevla_data.sim.scene import ARM_JOINTS

# LeRobot's robot type of the SO-101 follower and its feature names (`<motor>.pos`).
ROBOT_TYPE = "so101_follower"
ACTION_NAMES = tuple(f"{j}.pos" for j in ARM_JOINTS)
# Normalized range per joint: arm [-100, 100], gripper [0, 100].
ARM_RANGE = (-100.0, 100.0)
GRIPPER_RANGE = (0.0, 100.0)
UNIT_LOW = np.array([ARM_RANGE[0]] * 5 + [GRIPPER_RANGE[0]])
UNIT_HIGH = np.array([ARM_RANGE[1]] * 5 + [GRIPPER_RANGE[1]])


@dataclass(frozen=True)
class JointUnits:
    low_rad: np.ndarray
    high_rad: np.ndarray

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> "JointUnits":
        rng = np.array([model.joint(j).range for j in ARM_JOINTS])
        return cls(rng[:, 0].copy(), rng[:, 1].copy())

    def to_radians(self, units: np.ndarray) -> np.ndarray:
        frac = (np.asarray(units, dtype=np.float64) - UNIT_LOW) / (UNIT_HIGH - UNIT_LOW)
        return self.low_rad + frac * (self.high_rad - self.low_rad)

    def from_radians(self, rad: np.ndarray) -> np.ndarray:
        frac = (np.asarray(rad, dtype=np.float64) - self.low_rad) / (self.high_rad - self.low_rad)
        return UNIT_LOW + frac * (UNIT_HIGH - UNIT_LOW)


def clip_units(action: np.ndarray) -> np.ndarray:
    return np.clip(action, UNIT_LOW, UNIT_HIGH)
