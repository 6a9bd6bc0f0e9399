"""Waypoint planner for top-down pick-and-place, shared by the expert and the nominal policy.

The phase is read off the observation each call (no hidden controller state): carry the orange
to the basket while it is held, release above the basket, grasp when the jaws surround it,
descend when above it, otherwise travel above it. The chunk follows the waypoints of the
current and later phases in joint space at a bounded Cartesian speed, with a gravity
feed-forward so the position servos settle on target.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.policies.base import CHUNK
from cerevla_data.sim.twin import Twin


@dataclass(frozen=True)
class PlannerConfig:
    speed: float = 0.05  # m/s of the grasp point along a plan (the lookahead makes it faster)
    travel_height: float = 0.09  # grasp-point height for travel, m (orange clears the walls)
    open_rad: float = 1.0  # gripper opening to approach the orange
    close_rad: float = -0.17  # squeeze target: the servo stops on the orange
    gripper_speed: float = 4.0  # rad/s
    xy_tol: float = 0.008  # "above the target" tolerance to start descending, m
    descend_tol: float = 0.015  # keep descending while within this, once below travel height
    lookahead: int = 3  # ticks the chunk leads the measured posture (servo lag)
    ik_spacing: float = 0.015  # IK every this many metres along a segment (straight lines)
    grasp_tol: float = 0.005  # jaws "around" the orange, m
    release_tol: float = 0.015  # orange "above the basket", m


@dataclass(frozen=True)
class Waypoint:
    pos: np.ndarray  # grasp-point target, m
    gripper: float  # rad


class Planner:
    def __init__(self, twin: Twin, cfg: PlannerConfig = PlannerConfig()):
        self.cfg = cfg
        self.units = twin.units
        self.kin = Kinematics(twin.model)
        self.kp = twin.model.actuator_gainprm[twin.physics.ctrl_ids, 0].copy()
        self.dt = twin.control_dt
        self.radius = twin.task.scene.orange_radius
        self.basket_half = twin.task.scene.basket_inner_half
        self._ik: dict[tuple[int, ...], np.ndarray] = {}

    def reset(self) -> None:
        # The IK cache is per episode, so an episode never depends on the ones before it.
        self._ik.clear()

    def _solve(self, pos: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """IK, cached on the target rounded to 0.5 mm: most waypoints stay put between ticks."""
        key = tuple(np.round(pos / 5e-4).astype(int))
        if key not in self._ik:
            self._ik[key] = self.kin.solve(pos, seed)
        return self._ik[key].copy()

    def waypoints(self, eef: np.ndarray, goal: np.ndarray, orange: np.ndarray, grasped: bool) -> list[Waypoint]:
        c = self.cfg
        up = lambda p: np.array([p[0], p[1], c.travel_height])  # noqa: E731
        above_basket = up(goal)
        release = [Waypoint(above_basket, c.close_rad), Waypoint(above_basket, c.open_rad)]
        if grasped:
            if np.linalg.norm(orange[:2] - goal[:2]) < c.release_tol:
                return release[1:]
            lift = [] if eef[2] > c.travel_height - 0.015 else [Waypoint(up(eef), c.close_rad)]
            return lift + release
        in_basket = np.all(np.abs(orange[:2] - goal[:2]) < self.basket_half) and orange[2] < 0.1
        if in_basket:  # released: back off upward with the jaws open
            return [Waypoint(up(eef) + [0, 0, 0.02], c.open_rad)]
        target = np.array(orange)
        carry = [Waypoint(up(target), c.close_rad)] + release
        grasp = [Waypoint(target, c.open_rad), Waypoint(target, c.close_rad)] + carry
        if np.linalg.norm(eef - target) < c.grasp_tol:
            return grasp[1:]
        xy_err = np.linalg.norm(eef[:2] - target[:2])
        descending = eef[2] < c.travel_height - 0.015
        if xy_err < (c.descend_tol if descending else c.xy_tol):
            return grasp
        rise = [] if eef[2] > c.travel_height - 0.02 else [Waypoint(up(eef), c.open_rad)]
        return rise + [Waypoint(up(target), c.open_rad)] + grasp

    def chunk(self, joints: np.ndarray, eef_pos: np.ndarray, goal: np.ndarray, orange: np.ndarray,
              grasped: bool) -> np.ndarray:
        """(CHUNK, 6) goal positions in follower units, from the measured joints (follower units) and
        grasp point, the goal and the object position, and whether the object is held.

        The plan starts from the measured joints plus the servos' gravity sag (the command that
        holds them there) and is sampled `lookahead` ticks ahead: position servos lag their
        target, and leading them is what lets a policy that replans from measurements keep pace.
        """
        c = self.cfg
        q = self.units.to_radians(joints)
        q[:5] += self.kin.gravity_offset(q, self.kp)[:5]
        pos = np.array(eef_pos, dtype=np.float64)
        out: list[np.ndarray] = []
        for wp in self.waypoints(pos, goal, orange, grasped):
            dist = np.linalg.norm(wp.pos - pos)
            ticks = max(dist / (c.speed * self.dt), abs(wp.gripper - q[5]) / (c.gripper_speed * self.dt), 1.0)
            n_ticks = int(np.ceil(ticks))
            # Knots on a straight line, spaced from the waypoint back, so they stay put (and hit
            # the IK cache) while the arm advances; joint-space interpolation between knots.
            n_knots = max(1, int(np.ceil(dist / c.ik_spacing)))
            back = (pos - wp.pos) / max(dist, 1e-12) * c.ik_spacing
            knots = [q]
            for j in range(n_knots - 1, -1, -1):
                k = self._solve(wp.pos + j * back, knots[-1])
                k[5] = wp.gripper
                k[:5] += self.kin.gravity_offset(k, self.kp)[:5]
                knots.append(k)
            knots = np.array(knots)
            # Progress along the segment: distance for the arm, a linear ramp for the gripper.
            at = np.concatenate([[0.0], dist - np.arange(n_knots - 1, -1, -1) * c.ik_spacing]) / max(dist, 1e-12)
            at[0], at[-1] = 0.0, 1.0
            t = np.arange(1, n_ticks + 1) / n_ticks
            seg = np.stack([np.interp(t, at, knots[:, j]) for j in range(5)], axis=1)
            grip = q[5] + t * (wp.gripper - q[5])
            out.extend(np.column_stack([seg, grip]))
            q, pos = knots[-1], wp.pos
            if len(out) >= CHUNK + c.lookahead:
                break
        out.extend([q] * max(0, CHUNK + c.lookahead - len(out)))  # hold the last waypoint
        traj = np.array(out[c.lookahead : c.lookahead + CHUNK])
        return self.units.from_radians(traj)
