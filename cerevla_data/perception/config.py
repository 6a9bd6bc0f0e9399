"""`PerceptionConfig`: the camera calibrations plus the small scene description the estimator needs.

One JSON file (written by `cerevla-deploy calibrate-camera` or by hand; the twin makes its own
with `twin_perception_config`):

    {"format": "cerevla.perception/1",
     "cameras": {"front": {width, height, K, dist, parent: "base", rotation, translation},
                 "wrist": {..., parent: "gripper"}},          # wrist optional
     "orange": {"radius": 0.025, "radius_range": [0.02, 0.03], "hue": [8, 20], "min_saturation": 200,
                "min_value": 40},
     "table_z": 0.0,
     "basket": {"goal": [0.2, 0.17, 0.03], "inner_half": 0.06},
     "held_gripper": [20, 41], "min_confidence": 0.35, "held_offset": [-0.0076, 0.0004, -0.0048]}

Lengths in metres in the robot base frame; hue/saturation/value in OpenCV's HSV (H 0-180).
`radius` is the orange's nominal radius; `radius_range` the sizes an orange may have (default the
nominal -20 % / +20 %): the estimator measures each silhouette's size, takes a blob outside the
range for something else, and uses the measured radius where it differs from the nominal.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cerevla_data.atomic import write_json
from cerevla_data.errors import InputError
from cerevla_data.perception.calibration import CameraCalibration

FORMAT = "cerevla.perception/1"
REQUIRED_CAMERA = "front"


@dataclass(frozen=True)
class OrangeColour:
    """HSV thresholds of the orange. Measured on the twin's renders: the orange is H 15-17,
    S >= 236 (1st percentile); the basket is H 15 but S ~170, the yellow arm H 23-24."""

    hue: tuple[int, int] = (8, 20)
    min_saturation: int = 200
    min_value: int = 40


@dataclass(frozen=True)
class PerceptionConfig:
    cameras: dict[str, CameraCalibration]
    basket_goal: tuple[float, float, float]
    basket_inner_half: float
    orange_radius: float = 0.025
    radius_range: tuple[float, float] | None = None  # None: the nominal radius -20 % / +20 %
    colour: OrangeColour = field(default_factory=OrangeColour)
    table_z: float = 0.0
    # Gripper (follower units, 0-100) while it holds the orange: on the twin 26-37 holding the
    # 50 mm orange, >= 44 open; an empty gripper closes below 20.
    held_gripper: tuple[float, float] = (20.0, 41.0)
    min_confidence: float = 0.35
    # Where a held orange's centre sits relative to the `grasp` site, in the gripper body's
    # frame (m): measured on the twin, 1,442 held ticks of 12 episodes (residual 2.8 mm median;
    # `benchmarks/bench_perception.py` measures it again).
    held_offset: tuple[float, float, float] = (-0.0076, 0.0004, -0.0048)

    def __post_init__(self) -> None:
        if REQUIRED_CAMERA not in self.cameras:
            raise ValueError(f"a perception config needs a {REQUIRED_CAMERA!r} camera")
        if self.radius_range is None:
            object.__setattr__(self, "radius_range", (0.8 * self.orange_radius, 1.2 * self.orange_radius))

    def with_camera(self, calib: CameraCalibration) -> "PerceptionConfig":
        return replace(self, cameras={**self.cameras, calib.name: calib})

    def to_dict(self) -> dict[str, Any]:
        c = self.colour
        return {
            "format": FORMAT,
            "cameras": {name: cal.to_dict() for name, cal in self.cameras.items()},
            "orange": {"radius": self.orange_radius, "radius_range": list(self.radius_range), "hue": list(c.hue),
                       "min_saturation": c.min_saturation, "min_value": c.min_value},
            "table_z": self.table_z,
            "basket": {"goal": list(self.basket_goal), "inner_half": self.basket_inner_half},
            "held_gripper": list(self.held_gripper),
            "min_confidence": self.min_confidence,
            "held_offset": list(self.held_offset),
        }

    @classmethod
    def from_dict(cls, d: Any, path: str | Path | None = None) -> "PerceptionConfig":
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            got = d.get("format") if isinstance(d, dict) else type(d).__name__
            raise InputError(path, f"not a perception config (format {got!r}, expected {FORMAT!r})")
        cams = d.get("cameras")
        if not isinstance(cams, dict) or REQUIRED_CAMERA not in cams:
            raise InputError(path, f"needs a calibration for the {REQUIRED_CAMERA!r} camera under 'cameras'")
        cameras = {name: CameraCalibration.from_dict(name, c, path) for name, c in cams.items()}
        if cameras[REQUIRED_CAMERA].parent != "base":
            raise InputError(path, f"cameras.{REQUIRED_CAMERA}.parent must be 'base' (a fixed camera)")
        try:
            o, b = d["orange"], d["basket"]
            hue = tuple(int(h) for h in o["hue"])
            goal = tuple(float(x) for x in b["goal"])
            held = tuple(float(x) for x in d.get("held_gripper", cls.held_gripper))
            offset = tuple(float(x) for x in d.get("held_offset", cls.held_offset))
            span = o.get("radius_range")
            span = None if span is None else tuple(float(x) for x in span)
            out = cls(cameras=cameras, basket_goal=goal, basket_inner_half=float(b["inner_half"]),
                      orange_radius=float(o["radius"]), radius_range=span,
                      colour=OrangeColour(hue, int(o["min_saturation"]), int(o["min_value"])),
                      table_z=float(d["table_z"]), held_gripper=held,
                      min_confidence=float(d.get("min_confidence", cls.min_confidence)), held_offset=offset)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(path, f"missing or malformed entry ({type(err).__name__}: {err})") from None
        if len(hue) != 2 or len(goal) != 3 or len(held) != 2 or len(offset) != 3 or out.orange_radius <= 0 or out.basket_inner_half <= 0:
            raise InputError(path, "orange.hue and held_gripper take 2 numbers, basket.goal 3; radius and "
                             "inner_half must be positive")
        if not all(np.isfinite([*goal, out.table_z, out.orange_radius, out.basket_inner_half])):
            raise InputError(path, "non-finite scene value")
        lo, hi = out.radius_range if len(out.radius_range) == 2 else (1.0, 0.0)
        if not 0 < lo <= out.orange_radius <= hi:
            raise InputError(path, f"orange.radius_range must be 2 numbers around the radius "
                             f"{out.orange_radius} (got {list(out.radius_range)})")
        return out


def read_config(path: str | Path) -> PerceptionConfig:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "perception config not found")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(path, f"not a readable JSON perception config ({type(err).__name__})") from None
    return PerceptionConfig.from_dict(doc, path)


def write_config(config: PerceptionConfig, path: str | Path) -> Path:
    return write_json(config.to_dict(), path)
