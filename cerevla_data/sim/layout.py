"""What a backend's episodes record (`Layout`, read by `collect`): an env describes its dataset
here, without importing the writer (and LeRobot with it)."""

from __future__ import annotations

from dataclasses import dataclass

from cerevla_data.sim.scene import SceneConfig
from cerevla_data.sim.units import ACTION_NAMES, ROBOT_TYPE

RECORD_IMAGE_SIZE = (640, 480)  # (width, height) of recorded camera videos, as lerobot-record's default
FPS = round(SceneConfig.control_hz)  # the twin records one frame per control tick
XYZ = ["x", "y", "z"]


@dataclass(frozen=True)
class Layout:
    """What a backend's episodes record; the defaults are the SO-101 twin's."""

    fps: int = FPS
    robot_type: str = ROBOT_TYPE
    action_names: tuple[str, ...] = ACTION_NAMES
    state_names: tuple[str, ...] = ACTION_NAMES
    env_state_names: tuple[str, ...] = tuple([f"orange.{a}" for a in XYZ] + [f"basket.{a}" for a in XYZ])
    closure: bool = False  # record the relation's articulated-joint error (`observation.closure_error`)
    perception: bool = True  # record the estimator's features (`observation.perception`): the twin's
    cameras: tuple[str, ...] = ()  # `observation.images.<camera>` video features, as lerobot-record writes them
    image_size: tuple[int, int] = RECORD_IMAGE_SIZE  # width, height

    @property
    def action_dim(self) -> int:
        return len(self.action_names)


def layout_of(env) -> Layout:
    """The env's layout (a backend may define `dataset_layout()`), the twin's otherwise."""
    make = getattr(env, "dataset_layout", None)
    return make() if make is not None else Layout()
