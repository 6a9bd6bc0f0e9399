"""The `error_model:FILE` perception source: the orange estimator's output without rendering.

Per tick, from the twin's true state: the render model (`TwinCameras`, whose renderer is never
created) is posed, each calibrated camera's view of the orange is ray-cast
(`perception.raycast`), the views go through the estimator's own steps after segmentation, and
the calibrated `ErrorModel` turns those camera estimates into what the rendered estimator
reports (misses, errors, held-test disagreements), drawing from a generator seeded by the
episode seed and the tick at which the draws were last renewed (each tick renews them with
probability 1 - the model's persistence, itself drawn from the seed and the tick): the same
episode gives the same perception, and a restored tick draws what it drew before. A stand-in
for the rendered estimator that every table names.
"""

from __future__ import annotations

import numpy as np

from cerevla_data.perception.error_model import ErrorModel, read_error_model
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.raycast import MAX_SAMPLES, RayCaster, View
from cerevla_data.runtime.observation import RobotObs, perceived
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.twin import Observation, Twin

SALT = 0x0E770  # keeps these draws apart from every other stream seeded by the episode seed
RENEW_SALT = 0x0E771  # the stream that decides at which ticks the draws are renewed
RESTING_BAND = 0.005  # m above the rest height that still counts as on the table


def place(twin: Twin, o: Observation) -> str:
    """Where the orange truly is (a situation class of PLACES): held (the jaws grasp it), in the
    basket, resting on the table, or in the air (lifted, falling, pushed up)."""
    if o.grasped:
        return "held"
    if twin.task.in_basket(twin.physics):
        return "basket"
    return "table" if o.env_state[2] < twin.task.scene.orange_radius + RESTING_BAND else "air"


class Emulation:
    """The estimator's camera estimates from ray-cast views on the twin's render model."""

    def __init__(self, twin: Twin, estimator: OrangeEstimator, cameras=None, max_samples: int = MAX_SAMPLES):
        cfg = estimator.config
        sizes = {(c.width, c.height) for c in cfg.cameras.values()}
        if len(sizes) != 1:
            raise ValueError(f"the cameras have different image sizes {sorted(sizes)}")
        (w, h), = sizes
        self.twin, self.estimator = twin, estimator
        self.cameras = cameras or TwinCameras(tuple(cfg.cameras), w, h, scene=twin.task.scene)
        self.caster = RayCaster(self.cameras.model, cfg.cameras, cfg.orange_radius, max_samples)

    def __call__(self, o: Observation, posed: bool = False) -> tuple[dict[str, View], dict, np.ndarray]:
        """(views, camera estimates, held point) at the twin's present state; `posed`: the
        render model already shows it (a `TwinCameras.render` just ran)."""
        if not posed:
            self.cameras.set_state(self.twin.physics.data)
        views = self.caster.views(self.cameras.data)
        per_cam, grasp, _ = self.estimator.camera_estimates(  # one blob a camera: never ambiguous
            {n: () if v.blob is None else (v.blob,) for n, v in views.items()}, o.joints)
        return views, per_cam, grasp


class ErrorModelView:
    """`TwinView(twin, "error_model:FILE")` dispatches here."""

    def __init__(self, twin: Twin, path: str):
        self.twin = twin
        self.model: ErrorModel = read_error_model(path)
        self.estimator = OrangeEstimator(self.model.config)
        self.emulation = Emulation(twin, self.estimator, max_samples=self.model.max_samples)
        self.seed = 0
        self._last = (-2, 0)  # (tick, the tick its draws were renewed at)

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self._last = (-2, 0)

    def _renewed(self, tick: int) -> bool:
        return tick <= 0 or np.random.default_rng([RENEW_SALT, self.seed, tick]).random() >= self.model.persistence_

    def renewal(self, tick: int) -> int:
        """The tick whose draws this tick repeats: itself, or the last one before it that renewed
        them (a function of the seed and the tick alone, so a restored tick draws the same)."""
        if self.model.persistence_ <= 0.0:
            return tick
        last_tick, last_block = self._last
        if tick == last_tick + 1:  # the usual case: one tick after the last
            block = tick if self._renewed(tick) else last_block
        else:
            block = tick
            while not self._renewed(block):
                block -= 1
        self._last = (tick, block)
        return block

    def __call__(self, o: Observation) -> RobotObs:
        views, per_cam, grasp = self.emulation(o)
        rng = np.random.default_rng([SALT, self.seed, self.renewal(self.twin.tick)])
        per_cam = self.model.perturb(per_cam, {n: v.fraction for n, v in views.items()}, place(self.twin, o),
                                     o.env_state[:3], self.estimator.closed(o.joints), rng)
        return perceived(o, self.estimator, self.estimator.combine(per_cam, grasp))

