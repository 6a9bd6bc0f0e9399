"""FRR: flow-matching residual refinement of a frozen VLA's cached plan (paper, "Frozen Planning
and Residual Refinement"), trained on frames tables, usable as the twin's residual source; its
per-tick proposal exports to one ONNX graph (`cerevla-models export DIR`, frr/export.py)."""

from cerevla_models.frr.arm_state import ArmState
from cerevla_models.frr.configuration_frr import FRRConfig, FRRTrainConfig
from cerevla_models.frr.dataset import config_for_frames, frames_to_data
from cerevla_models.frr.decision import decide, draw_noise, propose
from cerevla_models.frr.inference import FRRResidual
from cerevla_models.frr.modeling_frr import FRRModel
from cerevla_models.frr.training import PAPER_PARAMS, count_params, train

__all__ = [
    "ArmState", "FRRConfig", "FRRTrainConfig", "FRRModel", "FRRResidual", "PAPER_PARAMS", "config_for_frames",
    "count_params", "decide", "draw_noise", "frames_to_data", "propose", "train",
]
