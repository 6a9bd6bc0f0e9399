"""Is each camera still where its calibration says? Checked on every tick, from the orange itself.

Two calibrated cameras that both see one resting orange must place it at one point: the
estimator's error there is about a millimetre (`benchmarks/bench_perception.py`), while a camera
moved by a centimetre or turned by a degree after calibration moves its estimate by about as
much, and always the same way. `CalibrationMonitor` keeps the last `window` such paired
sightings and fires, once and for good, when their median offset (per axis, so that noise cancels
and a steady offset stays) passes `threshold`; from then on the run's estimates are
unknown (NaN: the governor's fail-closed rule, the nominal action) and the reason is one line
for the terminal and the run log. With one camera there is nothing to compare: `checks` is False
and the run says so at its start (`cerevla-deploy calibrate-camera --check` re-checks a camera
against the board at its measured pose).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from cerevla_data.perception.config import PerceptionConfig
from cerevla_data.perception.orange import OrangeEstimate

PAIRED = ("front", "wrist")
MIN_CONFIDENCE = 0.8  # each camera sees most of the orange: a more hidden one's arc fit is off by mm
RESTING_MARGIN = 0.01  # m above the rest height a sighting still counts as resting


@dataclass
class CalibrationMonitor:
    config: PerceptionConfig
    window: int = 8
    threshold: float = 0.003  # m, the median front-wrist offset's length (unmoved twin cameras: <= 1.7 mm over 3,000 ticks)
    _recent: deque = field(init=False, repr=False)
    _top: float = field(init=False, repr=False)
    reason: str | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._recent = deque(maxlen=self.window)
        cfg = self.config
        # The highest a resting orange's centre sits (the basket floor or the table, the largest radius).
        self._top = max(cfg.table_z, cfg.basket_goal[2] - cfg.orange_radius) + cfg.radius_range[1] + RESTING_MARGIN

    @property
    def checks(self) -> bool:
        return all(c in self.config.cameras for c in PAIRED)

    def reset(self) -> None:
        self._recent.clear()
        self.reason = None

    def update(self, estimate: OrangeEstimate) -> str | None:
        """The reason the cameras disagree with their calibration (None while they agree)."""
        if self.reason is None and self.checks:
            d = self._disagreement(estimate)
            if d is not None:
                self._recent.append(d)
                med = float(np.linalg.norm(np.median(np.asarray(self._recent), axis=0)))
                if len(self._recent) == self.window and med > self.threshold:
                    self.reason = (f"the front and wrist cameras place the orange {med * 1e3:.0f} mm apart (median over "
                                   f"{self.window} sightings; calibrated cameras agree within "
                                   f"{self.threshold * 1e3:.0f} mm): a camera moved since calibration; re-run "
                                   "`cerevla-deploy calibrate-camera`")
        return self.reason

    def checked(self, estimate: OrangeEstimate) -> tuple[OrangeEstimate, str | None]:
        """The estimate as a run may use it (unknown once the cameras disagree with their
        calibration) and the notice that says why (None while they agree)."""
        notice = self.update(estimate)
        return (OrangeEstimate.unknown() if notice else estimate), notice

    def _disagreement(self, e: OrangeEstimate) -> np.ndarray | None:
        """The front camera's point minus the wrist camera's, for a resting orange both see well."""
        a, b = e.front, e.wrist
        if e.held or a is None or b is None or a.at_grasp or b.at_grasp:
            return None
        if min(a.confidence, b.confidence) < MIN_CONFIDENCE:
            return None
        if max(a.xyz[2], b.xyz[2]) > self._top:
            return None  # lifted, or falling: where the size-for-height ambiguity lives
        return a.xyz - b.xyz
