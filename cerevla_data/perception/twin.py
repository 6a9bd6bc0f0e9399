"""The twin's own perception config: its cameras' true calibrations and the scene's basket.

With it the estimator runs on the twin without a calibration step; tests also run it with a
calibration recovered by `calibrate-camera` from rendered boards.
"""

from __future__ import annotations

import mujoco
import numpy as np

from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.scene import SceneConfig, build_model


def basket_goal(scene: SceneConfig = SceneConfig()) -> np.ndarray:
    """The `basket_goal` site of the physics model (where a resting orange's centre sits)."""
    model = build_model(scene)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return data.site_xpos[model.site("basket_goal").id].copy()


def twin_perception_config(cameras=None, scene: SceneConfig = SceneConfig()) -> PerceptionConfig:
    """From a `TwinCameras` (default: front and wrist at 640x480)."""
    if cameras is None:
        cameras = TwinCameras(scene=scene)
    return PerceptionConfig(cameras=dict(cameras.calibrations()), basket_goal=tuple(basket_goal(scene).tolist()),
                            basket_inner_half=scene.basket_inner_half, orange_radius=scene.orange_radius)
