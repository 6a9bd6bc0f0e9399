"""A stand-in for a LeRobot camera that shows the twin: frames rendered from a state callable.

Shaped like `lerobot.cameras.camera.Camera` (connect / read / async_read / read_latest /
disconnect / is_connected, width, height, fps), so a fake SO-101 robot in tests can hand the
estimator the frames a real camera would: `FakeTwinCamera("front", lambda: twin.physics.data)`.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.render.perturb import PerturbedCameras


class FakeTwinCamera:
    """`shift` (m, along the camera's own axes): the camera bumped after its calibration."""

    def __init__(self, name: str, state: Callable[[], Any], width: int = 640, height: int = 480, fps: int = 30,
                 shift: tuple[float, float, float] | None = None):
        self.name, self.state, self.width, self.height, self.fps = name, state, width, height, fps
        self.shift = shift
        self._cameras: TwinCameras | None = None

    @property
    def is_connected(self) -> bool:
        return self._cameras is not None

    def connect(self, warmup: bool = True) -> None:
        if self.shift is None:
            self._cameras = TwinCameras((self.name,), self.width, self.height)
        else:
            self._cameras = PerturbedCameras((self.name,), self.width, self.height)
            self._cameras.move_camera(self.name, shift=self.shift)

    def read(self) -> np.ndarray:
        if self._cameras is None:
            raise RuntimeError(f"FakeTwinCamera({self.name}) is not connected")
        return self._cameras.render(self.state())[self.name]

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def disconnect(self) -> None:
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None
