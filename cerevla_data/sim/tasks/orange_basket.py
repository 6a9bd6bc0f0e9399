"""so101_orange_basket: "Grab the orange to basket".

Stages: approach (bring the jaws to the orange) -> place (bring the orange to the basket).
The stage is a pure function of the physics state: place once the orange is held or already in
the basket, approach otherwise. There is no articulated object, so the closure error is 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.physics import Physics
from cerevla_data.sim.scene import SceneConfig, build_model
from cerevla_data.sim.tasks.base import APPROACH, PLACE, RELATION_DIM, Task


@dataclass
class OrangeBasket(Task):
    name: str = "so101_orange_basket"
    instruction: str = "Grab the orange to basket"
    scene: SceneConfig = field(default_factory=SceneConfig)
    time_limit_ticks: int = 600  # 20 s at 30 Hz
    # Orange start region (x, y) in metres, well inside the arm's top-down reach.
    spawn_low: tuple[float, float] = (0.18, -0.13)
    spawn_high: tuple[float, float] = (0.27, 0.05)
    start_grasp_point: tuple[float, float, float] = (0.20, -0.02, 0.10)
    rest_speed: float = 0.03  # m/s: "at rest" for success

    def __post_init__(self) -> None:
        model = build_model(self.scene)
        self._orange_body = model.body("orange").id
        self._orange_geom = model.geom("orange").id
        self._orange_qpos = model.joint("orange").qposadr[0]
        self._orange_dof = model.joint("orange").dofadr[0]
        self._grasp_site = model.site("grasp").id
        self._goal_site = model.site("basket_goal").id
        # Per-geom lookup: 1 = fixed jaw (gripper body), 2 = moving jaw, 0 = anything else.
        self._jaw_side = np.zeros(model.ngeom + 1, dtype=np.int8)  # index -1 = "no geom"
        self._jaw_side[:-1][model.geom_bodyid == model.body("gripper").id] = 1
        self._jaw_side[:-1][model.geom_bodyid == model.body("moving_jaw_so101_v1").id] = 2
        self._basket_xy = np.array(self.scene.basket_center)
        q_seed = np.array([0.0, -1.0, 1.0, 1.2, 0.0, 1.2])
        self.start_q = Kinematics(model).solve(np.array(self.start_grasp_point), q_seed, iters=200)

    # -- episode -----------------------------------------------------------------------
    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        m, d = physics.model, physics.data
        mujoco.mj_resetData(m, d)
        xy = rng.uniform(self.spawn_low, self.spawn_high)
        d.qpos[self._orange_qpos : self._orange_qpos + 7] = [*xy, self.scene.orange_radius, 1, 0, 0, 0]
        d.qpos[physics.qpos_ids] = self.start_q
        d.ctrl[physics.ctrl_ids] = self.start_q
        mujoco.mj_forward(m, d)

    # -- relations ---------------------------------------------------------------------
    def positions(self, physics: Physics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(orange, grasp point, basket goal) world positions."""
        d = physics.data
        return d.xpos[self._orange_body], d.site_xpos[self._grasp_site], d.site_xpos[self._goal_site]

    def relation(self, physics: Physics) -> np.ndarray:
        obj, eef, goal = self.positions(physics)
        r = np.zeros(RELATION_DIM)
        r[0:3] = obj - eef
        r[3:6] = obj - goal
        return r

    def environment_state(self, physics: Physics) -> np.ndarray:
        obj, _, goal = self.positions(physics)
        return np.concatenate([obj, goal])

    def eef_position(self, physics: Physics) -> np.ndarray:
        return physics.data.site_xpos[self._grasp_site].copy()

    # -- predicates --------------------------------------------------------------------
    def _jaw_contacts(self, physics: Physics) -> tuple[bool, bool]:
        d = physics.data
        pairs = d.contact.geom[: d.ncon]
        other = np.where(pairs[:, 0] == self._orange_geom, pairs[:, 1], np.where(pairs[:, 1] == self._orange_geom, pairs[:, 0], -1))
        sides = self._jaw_side[other]
        return bool((sides == 1).any()), bool((sides == 2).any())

    def is_grasped(self, physics: Physics) -> bool:
        fixed, moving = self._jaw_contacts(physics)
        return fixed and moving

    def in_basket(self, physics: Physics) -> bool:
        obj = physics.data.xpos[self._orange_body]
        inside = np.all(np.abs(obj[:2] - self._basket_xy) < self.scene.basket_inner_half)
        return bool(inside and obj[2] < self.scene.basket_wall_height + self.scene.orange_radius)

    def stage(self, physics: Physics) -> int:
        return PLACE if self.is_grasped(physics) or self.in_basket(physics) else APPROACH

    def is_success(self, physics: Physics) -> bool:
        """Orange at rest inside the basket and released (no jaw touching it)."""
        speed = np.linalg.norm(physics.data.qvel[self._orange_dof : self._orange_dof + 3])
        return self.in_basket(physics) and speed < self.rest_speed and not any(self._jaw_contacts(physics))
