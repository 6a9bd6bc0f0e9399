"""The safety layer: the last thing every command passes before `send_action`, on every robot.

Rules, in the order `SafetyLayer.filter` applies them:

1. Non-finite commands never reach a motor. A non-finite governed action executes the nominal
   action; a non-finite nominal action holds the present position.
2. Joint limits: arm joints [-100, 100], gripper [0, 100] in follower units (LeRobot's
   `RANGE_M100_100` / `RANGE_0_100`), or tighter configured limits.
3. Maximum step per tick relative to the present position (LeRobot's `max_relative_target`
   idea, as `lerobot.robots.utils.ensure_safe_goal_position`): the goal is clipped to
   present +- max_step per joint. Applied last, so the goal never jumps, even when the
   present position sits outside the limits (then the arm moves toward them by max_step).

With the present position inside the limits the result satisfies both 2 and 3. Commands are
float32 values (LeRobot records actions as float32), rounded so that they stay inside the bounds.
`hold(present)` is the safe-stop command: the present position itself.

An action space of increments (LIBERO's OSC deltas, `SafetyLayer.for_deltas`) has no present
position to step from: rule 3 does not apply, and holding still is the zero command.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.sim.units import ARM_RANGE, GRIPPER_RANGE

ARM_RANGE_DEGREES = (-180.0, 180.0)

# Default maximum step per tick from the present position, follower units. The gripper squeezes
# an object: its goal lags the present position by ~35 units while it holds one.
MAX_STEP = 10.0
GRIPPER_MAX_STEP = 50.0

OK = "ok"
NONFINITE_GOVERNED = "nonfinite_governed"  # executed the nominal action instead
NONFINITE_NOMINAL = "nonfinite_nominal"  # held the present position


def follower_range(use_degrees: bool = False) -> tuple[np.ndarray, np.ndarray]:
    arm = ARM_RANGE_DEGREES if use_degrees else ARM_RANGE
    return np.array([arm[0]] * 5 + [GRIPPER_RANGE[0]]), np.array([arm[1]] * 5 + [GRIPPER_RANGE[1]])


@dataclass(frozen=True)
class SafetyResult:
    action: np.ndarray  # (6,) the goal to send
    source: str  # OK | NONFINITE_GOVERNED | NONFINITE_NOMINAL
    limit_clipped: bool
    step_clipped: bool


class SafetyLayer:
    __slots__ = ("low", "high", "max_step", "deltas", "counts")

    def __init__(self, low: np.ndarray, high: np.ndarray, max_step: np.ndarray, deltas: bool = False):
        self.low = np.asarray(low, dtype=np.float64).copy()
        self.high = np.asarray(high, dtype=np.float64).copy()
        self.max_step = np.asarray(max_step, dtype=np.float64).copy()
        self.deltas = deltas  # actions are increments: no step limit, hold = zero command
        if self.low.ndim != 1 or self.high.shape != self.low.shape or self.max_step.shape != self.low.shape:
            raise ValueError("low, high and max_step need one value per action dimension each")
        if not (np.all(self.low < self.high) and np.all(self.max_step > 0)):
            raise ValueError("need low < high and max_step > 0 per joint")
        self.counts = {"limit_clipped": 0, "step_clipped": 0, NONFINITE_GOVERNED: 0, NONFINITE_NOMINAL: 0}

    @classmethod
    def for_deltas(cls, low: np.ndarray, high: np.ndarray) -> "SafetyLayer":
        """Limits only, for an action space of increments (present positions do not bound them)."""
        low = np.asarray(low, dtype=np.float64)
        return cls(low, high, np.full(low.shape, np.inf), deltas=True)

    @property
    def dim(self) -> int:
        return len(self.low)

    @classmethod
    def from_config(cls, cfg, use_degrees: bool = False) -> "SafetyLayer":
        """From a `SafetyConfig`; configured limits may only tighten the follower's range."""
        low, high = follower_range(use_degrees)
        if cfg.low is not None:
            want = np.asarray(cfg.low, dtype=np.float64)
            if np.any(want < low):
                raise InputError(None, f"--safety.low {cfg.low} lies outside the follower range {low.tolist()}")
            low = want
        if cfg.high is not None:
            want = np.asarray(cfg.high, dtype=np.float64)
            if np.any(want > high):
                raise InputError(None, f"--safety.high {cfg.high} lies outside the follower range {high.tolist()}")
            high = want
        if np.any(low >= high):
            raise InputError(None, f"--safety.low must lie below --safety.high per joint ({low.tolist()} vs {high.tolist()})")
        step = np.array([cfg.max_step] * 5 + [cfg.gripper_max_step], dtype=np.float64)
        return cls(low, high, step)

    @classmethod
    def default(cls, use_degrees: bool = False) -> "SafetyLayer":
        """The follower's full range and the default maximum steps."""
        return cls(*follower_range(use_degrees), np.array([MAX_STEP] * 5 + [GRIPPER_MAX_STEP]))

    def clip(self, goal: np.ndarray, present: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        """Limits, then present +- max_step. `goal` and `present` must be finite. The result is
        a float32 value (what a run records) that still lies inside both bounds."""
        limited = np.clip(goal, self.low, self.high)
        if self.deltas:
            present = np.zeros_like(limited)  # no step limit (max_step is inf): only the limits bound it
        lo = np.maximum(self.low, present - self.max_step)
        hi = np.minimum(self.high, present + self.max_step)
        out = np.clip(limited, present - self.max_step, present + self.max_step)
        out32 = out.astype(np.float32)
        # Rounding can step just past a bound; take the neighbouring float32 inside it.
        out32 = np.where(out32 > hi, np.nextafter(out32, np.float32(-np.inf)), out32)
        out32 = np.where(out32 < lo, np.nextafter(out32, np.float32(np.inf)), out32)
        return out32.astype(np.float64), bool(np.any(limited != goal)), bool(np.any(out != limited))

    def filter(self, governed: np.ndarray, nominal: np.ndarray, present: np.ndarray) -> SafetyResult:
        """The command to send this tick. `present` is the position read this tick (finite)."""
        source = OK
        goal = governed
        if not np.all(np.isfinite(goal)):
            goal, source = nominal, NONFINITE_GOVERNED
            if not np.all(np.isfinite(goal)):
                goal, source = self.hold(present), NONFINITE_NOMINAL
        if source != OK:
            self.counts[source] += 1
        out, lim, step = self.clip(np.asarray(goal, dtype=np.float64), present)
        self.counts["limit_clipped"] += lim
        self.counts["step_clipped"] += step
        return SafetyResult(out, source, lim, step)

    def hold(self, present: np.ndarray) -> np.ndarray:
        """Safe-stop command: keep the present position (the zero increment for delta actions)."""
        if self.deltas:
            return np.zeros(self.dim)
        return np.array(present, dtype=np.float64)
