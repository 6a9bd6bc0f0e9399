"""Configuration of VLA-Corrector's dynamics model f (a typed dataclass, `config.json`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cerevla_data.runtime.vla_corrector import Z_DIM
from cerevla_data.sim.units import ROBOT_TYPE
from cerevla_models.pretrained import PretrainedConfig


@dataclass(frozen=True)
class DynamicsConfig(PretrainedConfig):
    type: ClassVar[str] = "dynamics"
    z_dim: int = Z_DIM  # grasp point (3), gripper (1), perceived object (3)
    action_dim: int = 6  # the SO-101's goal positions; LIBERO: OSC deltas + gripper (7)
    robot_type: str = ROBOT_TYPE  # of the frames it was trained on (checked against the task)
    k: int = 10  # the prediction is due k ticks later (the original's --safety_k=10)
    width: int = 128  # residual MLP width (the original: 1024..4096 on SigLIP tokens)
    blocks: int = 2
    action_embed_dim: int = 32
    # training loss: "cosine" (the original's published training command, --train-loss-type
    # cosine) or "both" (MSE + cosine_weight * cosine, its script default)
    loss: str = "cosine"
    cosine_weight: float = 1.0
