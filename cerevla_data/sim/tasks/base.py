"""The task interface the twin, the labeller and the policies share."""

from __future__ import annotations

import abc

import numpy as np

from cerevla_data.sim.physics import Physics
from cerevla_data.sim.scene import SceneConfig
from cerevla_data.tables import STAGES

# Relation map layout r_t = Phi_k(X_t): object-EEF offset, object-goal offset, closure error.
REL_OBJ_EEF = slice(0, 3)
REL_OBJ_GOAL = slice(3, 6)
REL_CLOSURE = 6
RELATION_DIM = 7
APPROACH, PLACE, CLOSURE = (STAGES.index(s) for s in ("approach", "place", "closure"))


def utility(relation: np.ndarray, stage: int) -> np.ndarray:
    """U_t of the paper (eq:h1_score): the stage's relevant distance, negated.

    `relation` may be (7,) or (..., 7); the stage is the one frozen at the anchor.
    """
    relation = np.asarray(relation, dtype=np.float64)
    if stage == APPROACH:
        return -np.linalg.norm(relation[..., REL_OBJ_EEF], axis=-1)
    if stage == PLACE:
        return -np.linalg.norm(relation[..., REL_OBJ_GOAL], axis=-1)
    if stage == CLOSURE:
        return -np.abs(relation[..., REL_CLOSURE])
    raise ValueError(f"unknown stage {stage}")


class Task(abc.ABC):
    name: str
    instruction: str
    scene: SceneConfig
    time_limit_ticks: int

    @abc.abstractmethod
    def initialize_episode(self, physics: Physics, rng: np.random.Generator) -> None:
        """Place the objects and the arm for a new episode."""

    @abc.abstractmethod
    def relation(self, physics: Physics) -> np.ndarray:
        """r_t, shape (RELATION_DIM,), in metres."""

    @abc.abstractmethod
    def stage(self, physics: Physics) -> int:
        """Current stage code, a pure function of the physics state (so snapshots need no task state)."""

    @abc.abstractmethod
    def is_grasped(self, physics: Physics) -> bool: ...

    @abc.abstractmethod
    def is_success(self, physics: Physics) -> bool: ...

    @abc.abstractmethod
    def environment_state(self, physics: Physics) -> np.ndarray:
        """Object and goal positions for observations."""

    def utility(self, physics: Physics, stage: int | None = None) -> float:
        return float(utility(self.relation(physics), self.stage(physics) if stage is None else stage))
