"""FRR's state s_t from the follower's joint reading, by the twin's MJCF forward kinematics.

Two layouts (`FRRConfig.state`):
- "paper" (8-d, eq:frr_context): grasp-point position (m, base frame), axis-angle orientation of
  the gripper frame (rad, base frame), and two gripper coordinates: the jaw angle (rad) and the
  gap between the two jaw pads (m). On the twin's episodes the rotation angle stays within
  1.5-1.7 rad, far from the axis-angle wrap at pi.
- "joints" (9-d, the default): the joint positions (follower units) and the FK grasp point (m).
  The residual lives in joint space; measured on held-out twin ticks with the same training,
  this layout put the corrected action closer to the expert than the paper's (benchmarks/README.md).
Either way everything comes from the joints, which the real arm reports.
- "observed": a robot that reports its pose itself, taken as is (LIBERO's Panda: EEF position,
  axis-angle and the two finger joints, the paper's 8-d s_t as LeRobot's LIBERO processor builds it).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cerevla_data.sim.scene import ARM_JOINTS, JAW_PADS, build_model
from cerevla_data.sim.units import JointUnits

STATE_DIM = 8  # the paper's layout
EEF = slice(0, 3)  # grasp point inside the paper's s_t
LAYOUTS = {"paper": (STATE_DIM, EEF), "joints": (len(ARM_JOINTS) + 3, slice(len(ARM_JOINTS), len(ARM_JOINTS) + 3)),
           "observed": (STATE_DIM, EEF)}


def layout(kind: str) -> tuple[int, slice]:
    """(width of s_t, where the grasp point sits in it) for a state layout."""
    if kind not in LAYOUTS:
        raise ValueError(f"unknown FRR state layout {kind!r}; known: {', '.join(LAYOUTS)}")
    return LAYOUTS[kind]


class ArmState:
    """Joint positions (follower units) -> s_t, one posture or a batch (a scratch MjData, never
    the simulated one)."""

    def __init__(self, model: mujoco.MjModel | None = None):
        self.model = model if model is not None else build_model()
        self.data = mujoco.MjData(self.model)
        self.units = JointUnits.from_model(self.model)
        self.qpos_ids = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.grasp = self.model.site("grasp").id
        self.frame = self.model.site("gripperframe").id
        self.pads = [self.model.geom(n).id for n in JAW_PADS]
        self.gripper = ARM_JOINTS.index("gripper")
        self._quat, self._rot = np.zeros(4), np.zeros(3)

    def state(self, joints: np.ndarray, kind: str) -> np.ndarray:
        """s_t in layout `kind` (float64): (n, d) for joints (n, 6), (d,) for one posture (6,)."""
        if kind == "observed":
            return np.asarray(joints, dtype=np.float64)
        paper = self(joints)
        if kind == "paper":
            return paper
        layout(kind)
        q = np.asarray(joints, dtype=np.float64)
        return np.concatenate([q, paper[..., EEF]], axis=-1)

    def __call__(self, joints: np.ndarray) -> np.ndarray:
        """The paper's s_t: (n, 8) float64 for joints (n, 6), or (8,) for one posture (6,)."""
        q = np.asarray(joints, dtype=np.float64)
        rad = self.units.to_radians(q.reshape(-1, len(ARM_JOINTS)))
        out = np.empty((len(rad), STATE_DIM))
        m, d = self.model, self.data
        for i, row in enumerate(rad):
            d.qpos[self.qpos_ids] = row
            mujoco.mj_kinematics(m, d)
            mujoco.mju_mat2Quat(self._quat, d.site_xmat[self.frame])
            mujoco.mju_quat2Vel(self._rot, self._quat, 1.0)
            out[i, EEF] = d.site_xpos[self.grasp]
            out[i, 3:6] = self._rot
            out[i, 6] = row[self.gripper]
            out[i, 7] = np.linalg.norm(d.geom_xpos[self.pads[0]] - d.geom_xpos[self.pads[1]])
        return out[0] if q.ndim == 1 else out
