"""Perception: camera calibrations and the orange estimator (one function on the twin, the arm
and recorded datasets). OpenCV (the `perception` extra) is imported only where frames are read.
The twin's own camera config is `perception.twin` (it reads the twin's render model)."""

from cerevla_data.perception.calibration import CameraCalibration, Pose
from cerevla_data.perception.config import PerceptionConfig, read_config, write_config
from cerevla_data.perception.orange import PERCEPTION_NAMES, OrangeEstimate, OrangeEstimator

__all__ = ["CameraCalibration", "OrangeEstimate", "OrangeEstimator", "PERCEPTION_NAMES", "PerceptionConfig", "Pose",
           "read_config", "write_config"]
