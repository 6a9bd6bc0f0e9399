"""Continuity in time: an orange the arm does not move stays where it was.

The estimator judges one frame, and on one frame an orange-coloured ball of the orange's size is
the orange. Over a run it is not: `OrangeTracker` remembers where the orange was last seen and
what could have moved it since. Per tick, an estimate that is not held is the orange when
- nothing is known yet (the first sighting), and no camera saw two things it could not settle
  (`OrangeEstimate.ambiguous`: with a look-alike in view from the start, either may be the
  orange, and the hint would keep a wrong guess until the scene changes);
- it lies within `gate` of the last place (noise, a roll), or of the grasp point (the arm pushed
  it there);
- it falls: last held, it is in the air below where it was held or below the jaws (within
  `gate` across); last in the air, it is below that place. A held orange is never seen resting
  elsewhere the next moment: the fall that would put it there passes through the air;
- otherwise it is something else, and the estimate is unknown (NaN: fail-closed), unless one
  place outside the gate persists: the orange was moved while unseen, or the first sighting was
  wrong (`confirm` such sightings, none at the last place between them).
Before all that, an estimate that is not held but lies at the jaws (within the few radii the
front camera misplaces a lifted orange by) while they are closed, and
that the wrist camera (the judge of held) does not see there, is unknown: an orange-coloured
thing behind a held orange merges with it in the wrist view or is all the wrist camera shows,
and the front camera takes the lifted orange for one resting below it.
The last place is also the estimator's hint: of two candidates that disagree (in one camera, or
between the cameras) the one at the last place is the orange. An unknown estimate keeps the
cameras' own estimates, which the calibration monitor compares.
"""

from __future__ import annotations

from collections import deque
from typing import Mapping

import numpy as np

from cerevla_data.perception.orange import DISAGREE_CAMERAS, OrangeEstimate, OrangeEstimator

# The gate's radius in orange radii: estimator noise is a few mm, a roll a centimetre a tick, and
# the jaws push the orange's centre no farther than about its diameter from the grasp point.
GATE_RADII = 2.0
CONFIRM = 30  # sightings (1 s at 30 Hz) of a new place before the orange is believed there
AIR = 0.01  # m above its resting height the orange is in the air (lifted, falling)


class OrangeTracker:
    """`OrangeTracker(estimator).estimate(images, joints)`, one call per tick; `reset()` per run."""

    def __init__(self, estimator: OrangeEstimator, confirm: int = CONFIRM):
        self.estimator, self.confirm = estimator, confirm
        cfg = estimator.config
        self.gate = GATE_RADII * cfg.orange_radius
        # how far from the jaws the front camera puts a lifted orange it takes for a resting one
        self.jaws = DISAGREE_CAMERAS * cfg.orange_radius
        self._wrist = "wrist" in cfg.cameras
        self._rest_top = max(cfg.table_z, cfg.basket_goal[2] - cfg.orange_radius) + cfg.radius_range[1] + AIR
        self._pending: deque = deque(maxlen=confirm)
        self.reset()

    def reset(self) -> None:
        self.last: np.ndarray | None = None  # the orange's last place (None: not seen yet)
        self._was = "rest"  # where the orange was when last seen: "held", "air" or "rest"
        self._pending.clear()
        self.rejected = 0  # ticks this run whose estimate was taken for something else

    def estimate(self, images: Mapping[str, np.ndarray], joints: np.ndarray) -> OrangeEstimate:
        e, grasp = self.estimator.estimate_at(images, joints, near=self.last)
        return self.update(e, grasp, self.estimator.closed(np.asarray(joints, np.float64)))

    def update(self, e: OrangeEstimate, grasp: np.ndarray, closed: bool = False) -> OrangeEstimate:
        """The estimate as the run may use it, given the grasp point at this tick and whether the
        jaws are in the range they hold the orange in."""
        if not e.known:
            return e
        if self.last is None and e.ambiguous and not e.held:
            return self._unknown(e)  # a first sighting beside an unsettled second thing is a guess
        if closed and self._wrist and not e.held and np.linalg.norm(e.xyz - grasp) <= self.jaws and (
                e.wrist is None or np.linalg.norm(e.wrist.xyz - e.xyz) > self.gate):
            # Jaws closed and the wrist camera (the judge of held) does not see it there (it sees
            # nothing, or something elsewhere): the orange may be held, and the front camera
            # takes a lifted orange it sees in part for one resting below it.
            return self._unknown(e)
        if self._continues(e.xyz, grasp) or e.held:
            return self._accept(e)
        self._pending.append(e.xyz)
        spread = np.linalg.norm(np.asarray(self._pending) - e.xyz, axis=1).max()
        if len(self._pending) == self.confirm and spread <= self.gate:
            return self._accept(e)  # one place, steadily: the orange is there now
        return self._unknown(e)

    def _unknown(self, e: OrangeEstimate) -> OrangeEstimate:
        self.rejected += 1
        return OrangeEstimate(np.full(3, np.nan), 0.0, False, "none", e.front, e.wrist)

    def _continues(self, xyz: np.ndarray, grasp: np.ndarray) -> bool:
        if self.last is None or min(np.linalg.norm(xyz - p) for p in (self.last, grasp)) <= self.gate:
            return True
        if self._was == "rest" or (self._was == "held" and xyz[2] <= self._rest_top):
            return False
        # falling from where it was last seen, or (released) from the jaws that held it
        above = (self.last,) if self._was == "air" else (self.last, grasp)
        return any(xyz[2] <= a[2] and np.linalg.norm(xyz[:2] - a[:2]) <= self.gate for a in above)

    def _accept(self, e: OrangeEstimate) -> OrangeEstimate:
        self.last = e.xyz.copy()
        self._was = "held" if e.held else "air" if e.xyz[2] > self._rest_top else "rest"
        self._pending.clear()
        return e
