"""FRR configuration (LeRobot style: a typed dataclass, stored as `config.json` next to the weights)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cerevla_data.sim.policies.base import CHUNK, REPLAN_EVERY
from cerevla_data.sim.backends import delta_actions_of_robot
from cerevla_data.sim.units import ROBOT_TYPE, UNIT_HIGH, UNIT_LOW
from cerevla_models.perception import VisualContext
from cerevla_models.pretrained import PretrainedConfig, TrainConfig

# SO-101 follower action bounds (follower units).
SO101_ACTION_LOW = tuple(UNIT_LOW.tolist())
SO101_ACTION_HIGH = tuple(UNIT_HIGH.tolist())
# A delta-action robot (LIBERO's Panda): OSC deltas and gripper normalized to [-1, 1]; half the
# gripper's range between expert and plan is a phase error (the SO-101's 25 units: a quarter).
DELTA_ACTION_BOUND = 1.0
DELTA_GRIPPER_PHASE = 1.0


@dataclass
class FRRConfig(VisualContext, PretrainedConfig):
    type: ClassVar[str] = "frr"
    title: ClassVar[str] = "FRR"
    # -- shapes (set from the frames table at training time) -------------------------------
    chunk_len: int = CHUNK
    action_dim: int = 6
    robot_type: str = ROBOT_TYPE  # of the frames it was trained on: the SO-101 (joint goals) or LIBERO's panda (deltas)
    # s_t layout (frr/arm_state.py): "joints" (q + FK grasp point), "paper" (8-d) or, for a
    # delta-action robot, "observed" (its own state reading as is)
    state: str = "joints"
    state_dim: int = 9  # 9 for "joints", 8 for "paper" (and LIBERO's observed state)
    history: int = 8  # s_{t-7:t}
    n_tasks: int = 1
    tasks: tuple[str, ...] = ()  # the instruction of each task_index (LeRobot's `task`), when the frames name them
    visual_dim: int = 0  # z_vis width: 9 for the `perception` column, 0 without visual context
    visual_column: str | None = None  # frames column read as z_vis ("perception"), if any
    replan_every: int = REPLAN_EVERY  # R: plan age is divided by R - 1
    action_low: tuple[float, ...] = SO101_ACTION_LOW
    action_high: tuple[float, ...] = SO101_ACTION_HIGH
    # -- network ---------------------------------------------------------------------------
    hidden_dim: int = 256  # context embedding
    flow_width: int = 64  # channels per token; 128 was 5 % closer to the expert at 1.6x the latency (benchmarks/README.md)
    flow_blocks: int = 3
    rows_per_token: int = 5  # chunk rows per flow token (one replan interval)
    time_embed_dim: int = 64
    # -- targets ---------------------------------------------------------------------------
    residual_percentile: float = 99.0  # s_Delta: this percentile of |A^E - Abar^N|, first R rows
    correction_threshold: float = 0.25  # |R*| (units of s_Delta) that counts as "needs correcting"
    gripper_phase_units: float = 25.0  # expert/nominal gripper disagreement that is a phase error
    value_discount: float = 0.99
    aux_weight: float = 0.1  # weight of each auxiliary head's loss (flow and reference: 1)
    no_correction_weight: float = 0.5  # correction supervision: flow-loss weight of the m_t = 0 ticks
    smooth_weight: float = 0.1  # weight of the flow-velocity regulariser (curvature along the chunk)
    # -- inference -------------------------------------------------------------------------
    n_candidates: int = 4
    heun_steps: int = 4

    @property
    def delta_actions(self) -> bool:
        """Actions are increments (LIBERO's OSC), not goals: the plan is not taken relative to the state."""
        return delta_actions_of_robot(self.robot_type)


@dataclass
class FRRTrainConfig(TrainConfig):
    batch_size: int = 256
    warmup_steps: int = 100
    device: str = "cpu"
