"""The perception vector both models read as visual context (issue #11's contract) and the
inputs derived from it.

The orange estimator writes, per tick, a frames column `perception` (list[float32], 9 values in
`PERCEPTION_FIELDS` order): the orange position in the robot base frame (m) as seen from the
front and from the wrist camera, each with a confidence in [0, 1] (zeros with confidence 0 where
a camera does not see it), and a held flag. At run time the caller hands the same 9 values in per
tick. Nothing here reads simulator truth.
"""

from __future__ import annotations

import torch

PERCEPTION_COLUMN = "perception"
ENV_STATE_COLUMN = "env_state"  # the perceived object (and goal) a frames table records beside it
PERCEPTION_FIELDS = ("front.x", "front.y", "front.z", "front.conf",
                     "wrist.x", "wrist.y", "wrist.z", "wrist.conf", "held")
PERCEPTION_DIM = len(PERCEPTION_FIELDS)
CAMERAS = ((0, 3), (4, 7))  # (first position index, confidence index) per camera
DERIVED_DIM = 10  # orange - grasp point per camera (2 x 3), fused (3), its distance (1)


class VisualContext:
    """For a model config with `visual_column` and `visual_dim` (FRR's z_vis, the RSSM's visual input)."""

    def visual_reading(self, obs):
        """What the robot gives at run time for the frames column the model was trained on: the
        perception vector, or for `env_state` the observation's (on LIBERO the `truth` stand-in)."""
        return obs.env_state if self.visual_column == ENV_STATE_COLUMN else obs.perception

    @property
    def perception(self) -> bool:
        """The visual context is the perception vector: the model adds the inputs derived from it."""
        return self.visual_column == PERCEPTION_COLUMN and self.visual_dim == PERCEPTION_DIM

    @property
    def visual_features(self) -> int:
        """Width of the visual block the model reads (the context plus what it derives from it)."""
        return self.visual_dim + (DERIVED_DIM if self.perception else 0)


def derived_features(perception: torch.Tensor, eef: torch.Tensor) -> torch.Tensor:
    """(..., DERIVED_DIM) from perception (..., 9) and the grasp point (..., 3), m.

    Per camera: the orange relative to the grasp point, zero where the camera does not see it
    (confidence 0). Fused: the confidence-weighted mean of the two estimates relative to the
    grasp point, zero when neither sees it, and its length. The grasp point comes from forward
    kinematics of the joints, so every input is something the real arm has.
    """
    rel, weights = [], []
    for p, c in CAMERAS:
        conf = perception[..., c : c + 1]
        seen = (conf > 0).to(perception.dtype)
        rel.append((perception[..., p : p + 3] - eef) * seen)
        weights.append(conf * seen)
    total = weights[0] + weights[1]
    fused = (weights[0] * rel[0] + weights[1] * rel[1]) / torch.clamp(total, min=1e-6)
    dist = torch.sqrt((fused * fused).sum(-1, keepdim=True) + 1e-12)
    return torch.cat([rel[0], rel[1], fused, dist], dim=-1)
