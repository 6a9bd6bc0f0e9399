"""FRR: flow-matching residual refinement of a frozen VLA's cached plan (paper, "Frozen Planning
and Residual Refinement"), trained on twin frames, usable as the twin's residual source."""

from cerevla_models.frr.configuration_frr import FRRConfig, FRRTrainConfig
from cerevla_models.frr.dataset import config_for_frames, frames_to_data
from cerevla_models.frr.inference import FRRResidual, propose
from cerevla_models.frr.modeling_frr import FRRModel
from cerevla_models.frr.training import PAPER_PARAMS, count_params, train

__all__ = [
    "FRRConfig", "FRRTrainConfig", "FRRModel", "FRRResidual", "PAPER_PARAMS", "config_for_frames",
    "count_params", "frames_to_data", "propose", "train",
]
