"""Forward and inverse kinematics of the SO-101 on a scratch MjData (never the simulated one).

IK is damped least squares on the grasp point's position, with "approach axis points down" as a
secondary task in the position task's null space (high targets cannot be reached pointing
straight down within the wrist limits; position wins there). It moves shoulder_pan,
shoulder_lift, elbow_flex and wrist_flex; wrist_roll and the gripper are held (a sphere does not
care about jaw yaw).
"""

from __future__ import annotations

import mujoco
import numpy as np

from cerevla_data.sim.scene import ARM_JOINTS

IK_JOINTS = ARM_JOINTS[:4]
DOWN = np.array([0.0, 0.0, -1.0])


class Kinematics:
    def __init__(self, model: mujoco.MjModel, damping: float = 0.02):
        self.model = model
        self.data = mujoco.MjData(model)
        self.qpos_ids = np.array([model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.dof_ids = np.array([model.joint(j).dofadr[0] for j in IK_JOINTS])
        self.range = np.array([model.joint(j).range for j in ARM_JOINTS])
        self.grasp_site = model.site("grasp").id
        self.frame_site = model.site("gripperframe").id  # its x axis runs out along the jaws
        self._lam2 = damping**2 * np.eye(3)
        self._eye_n = np.eye(len(self.dof_ids))
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _set(self, q: np.ndarray) -> None:
        self.data.qpos[self.qpos_ids] = q
        mujoco.mj_kinematics(self.model, self.data)

    def grasp_point(self, q: np.ndarray) -> np.ndarray:
        """World position of the point between the jaws for joint angles `q` (6, rad)."""
        self._set(q)
        return self.data.site_xpos[self.grasp_site].copy()

    def grasp_points(self, qs: np.ndarray) -> np.ndarray:
        return np.stack([self.grasp_point(q) for q in qs])

    def _step(self, jp: np.ndarray, jr: np.ndarray, e_p: np.ndarray, e_r: np.ndarray) -> np.ndarray:
        jp_pinv = jp.T @ np.linalg.inv(jp @ jp.T + self._lam2)
        dq = jp_pinv @ e_p
        null = self._eye_n - jp_pinv @ jp
        jrn = jr @ null
        # Damped pseudo-inverses leak into the null space near full reach; half gain on the
        # secondary task keeps it from pulling the grasp point off target there.
        return dq + 0.5 * null @ (jrn.T @ np.linalg.solve(jrn @ jrn.T + self._lam2, e_r - jr @ dq))

    def solve(self, target: np.ndarray, q_seed: np.ndarray, iters: int = 30, tol: float = 5e-4) -> np.ndarray:
        """Joint angles (6, rad) putting the grasp point at `target` with the jaws pointing down."""
        q = np.clip(np.array(q_seed, dtype=np.float64), self.range[:, 0], self.range[:, 1])
        n = len(self.dof_ids)
        for _ in range(iters):
            self._set(q)
            mujoco.mj_comPos(self.model, self.data)
            mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.grasp_site)
            e_p = target - self.data.site_xpos[self.grasp_site]
            axis = self.data.site_xmat[self.frame_site].reshape(3, 3)[:, 0]
            e_r = np.array([-axis[1], axis[0], 0.0])  # axis x DOWN, without np.cross's overhead
            if e_p @ e_p < tol * tol and e_r @ e_r < 1e-4:
                break
            jp, jr = self._jacp[:, self.dof_ids], self._jacr[:, self.dof_ids]
            dq = self._step(jp, jr, e_p, e_r)
            # A joint at its limit that the step pushes further out is taken out of the solve.
            lo, hi = self.range[:n, 0], self.range[:n, 1]
            stuck = ((q[:n] <= lo + 1e-9) & (dq < 0)) | ((q[:n] >= hi - 1e-9) & (dq > 0))
            if stuck.any():
                dq = self._step(jp * ~stuck, jr * ~stuck, e_p, e_r)
            scale = max(1.0, np.abs(dq).max() / 0.25)  # at most 0.25 rad per iteration
            q_new = np.clip(q[:n] + dq / scale, lo, hi)
            moved = np.abs(q_new - q[:n]).max()
            q[:n] = q_new
            if moved < 1e-4:  # converged as far as the limits allow (e.g. wrist at its stop)
                break
        return q

    def gravity_offset(self, q: np.ndarray, kp: np.ndarray) -> np.ndarray:
        """Steady-state sag of position servos at `q`: ctrl - q = gravity torque / kp.

        Adding it to a joint target makes the arm settle on the target instead of below it.
        """
        self._set(q)
        self.data.qvel[:] = 0.0
        mujoco.mj_comPos(self.model, self.data)
        bias = np.zeros(self.model.nv)
        mujoco.mj_rne(self.model, self.data, 0, bias)
        dofs = [self.model.joint(j).dofadr[0] for j in ARM_JOINTS]
        return bias[dofs] / kp
