"""LIBERO tasks behind the project's Task interface (`cerevla_data.sim.tasks.base`).

A `LiberoTask` reads everything off a `LiberoPhysics`: the relation map of the active subgoal
(`goals.GoalMap`), the stage, the grasp, and success by LIBERO's own checker (`_check_success`,
the BDDL goal). Stage, a pure function of the state: for the active subgoal,
- pick: place once the object is held (robosuite's `_check_grasp`, or touched by the closed hand),
  approach before;
- push: place while the hand touches the object, approach otherwise;
- open / close / turn on / turn off: closure while the hand touches the moving part, approach otherwise.
So a two-part task (LIBERO-10, or "open the top drawer and put the bowl inside") runs
approach -> closure -> approach -> place, subgoal by subgoal.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from cerevla_data.sim.libero.goals import GoalMap, Subgoal
from cerevla_data.sim.libero.physics import SETTLE_ACTION, LiberoPhysics
from cerevla_data.sim.libero.suites import STEP_CAPS, TaskFiles, task_files
from cerevla_data.sim.tasks.base import APPROACH, CLOSURE, PLACE, RELATION_DIM, REL_CLOSURE, REL_OBJ_EEF, REL_OBJ_GOAL, Task

N_SETTLE = 10  # LIBERO's evaluation steps a no-op this many times after loading an init state


@dataclass
class LiberoTask(Task):
    name: str = "libero_goal/put_the_bowl_on_the_plate"
    instruction: str = ""
    time_limit_ticks: int = 0
    files: TaskFiles | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.files = task_files(self.name)
        self.time_limit_ticks = self.time_limit_ticks or STEP_CAPS[self.files.suite]
        self.instruction = self.instruction or self.files.language
        self._maps: dict[int, GoalMap] = {}

    def bind(self, physics: LiberoPhysics) -> GoalMap:
        """The goal map of this physics (built on first use: it reads the parsed BDDL goal)."""
        key = id(physics)
        if key not in self._maps:
            self._maps[key] = GoalMap(physics.env)
        return self._maps[key]

    def subgoals(self, physics: LiberoPhysics) -> list[Subgoal]:
        return self.bind(physics).subgoals

    # -- episode -------------------------------------------------------------------------
    def initialize_episode(self, physics: LiberoPhysics, seed: int) -> None:
        """Episode `seed`: LIBERO's shipped init state `seed mod 50`, fixtures placed with numpy seeded
        by `seed`, then LIBERO's settle steps. Indexed, not sampled: seeds pair episodes across modes."""
        init = load_init_states(self.files)
        physics.reset_scene(seed)
        physics.load_init_state(init[seed % len(init)])
        physics.set_state(physics.get_state())  # canonical: the controller re-reads the loaded state
        for _ in range(N_SETTLE):
            physics.step(SETTLE_ACTION)
        physics.env.timestep = 0
        self.bind(physics)

    # -- relations -----------------------------------------------------------------------
    def active(self, physics: LiberoPhysics) -> tuple[GoalMap, Subgoal]:
        gm = self.bind(physics)
        return gm, gm.subgoals[gm.active()]

    def positions(self, physics: LiberoPhysics) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(object point, EEF, goal point, closure error) of the active subgoal."""
        gm, sg = self.active(physics)
        return gm.object_point(sg), self.eef_position(physics), gm.goal_point(sg), gm.closure_error(sg)

    def relation(self, physics: LiberoPhysics) -> np.ndarray:
        obj, eef, goal, closure = self.positions(physics)
        r = np.zeros(RELATION_DIM)
        r[REL_OBJ_EEF] = obj - eef
        r[REL_OBJ_GOAL] = obj - goal
        r[REL_CLOSURE] = closure
        return r

    def environment_state(self, physics: LiberoPhysics) -> np.ndarray:
        obj, _, goal, _ = self.positions(physics)
        return np.concatenate([obj, goal])

    def eef_position(self, physics: LiberoPhysics) -> np.ndarray:
        return physics.data.site_xpos[physics.robot.eef_site_id].copy()

    # -- predicates ----------------------------------------------------------------------
    def stage(self, physics: LiberoPhysics) -> int:
        gm, sg = self.active(physics)
        if sg.kind == "pick":
            return PLACE if gm.held(sg) else APPROACH
        if sg.kind == "push":
            return PLACE if gm.touching(sg) else APPROACH
        return CLOSURE if gm.touching(sg) else APPROACH

    def is_grasped(self, physics: LiberoPhysics) -> bool:
        gm, sg = self.active(physics)
        return gm.held(sg)

    def is_success(self, physics: LiberoPhysics) -> bool:
        return bool(physics.env._check_success())



@lru_cache(maxsize=4)
def load_init_states(files: TaskFiles) -> np.ndarray:
    """LIBERO's shipped init states (n, 79): time, qpos, qvel. Saved with torch; loaded with
    weights_only=True and only numpy's array reconstruction allowed, so no code runs on load."""
    import torch

    allowed = [(np._core.multiarray._reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray,
               (np.dtype, "numpy.dtype"), np.dtypes.Float64DType]
    with torch.serialization.safe_globals(allowed):
        return np.asarray(torch.load(files.init_states, weights_only=True), dtype=np.float64)
