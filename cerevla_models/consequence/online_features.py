"""The 21-d feature vector xi_t, one tick at a time, from a bounded rolling history.

Same definitions as the batch `cerevla_data.labels.features.compute_features` (read its module
docstring), so a governed run sees exactly the features H5 was fitted on: pushing an episode's
ticks in order gives, at every tick, the batch row of that tick (to rounding, ~1e-12).

Memory is bounded: the windows (10/25/50) look back only, so the history keeps the last
max(WINDOWS) + 1 ticks plus the episode's first tick (stage_progress_w falls back to it while
t < w). Null features are NaN here (the batch table's nulls): h1 terms without evidence, the
distances without eef/env_state, the stage terms without a stage. Motion terms read state and
actions, which every tick has.
"""

from __future__ import annotations

import math

import numpy as np

from cerevla_data.labels.features import CF_LOG_EPS, COS_EPS, TIME_LIMIT_TICKS
from cerevla_data.tables import FEATURE_NAMES, STAGES, WINDOWS

_IDX = {name: i for i, name in enumerate(FEATURE_NAMES)}
_PROGRESS = [_IDX[f"stage_progress_{w}"] for w in WINDOWS]
_MEANS = [[_IDX[f"{name}_{w}"] for name in ("residual_norm_mean", "cos_nominal_native_mean", "alpha_mean")] for w in WINDOWS]
_ONEHOT = _IDX[f"stage_onehot_{STAGES[0]}"]  # the three one-hot columns are contiguous, in stage order
_SPAN = max(WINDOWS) + 1  # rows t - max(W) .. t
_CAPACITY = 16 * _SPAN  # compact the buffer once every ~15 * 51 ticks, not every tick
_MOTION, _DIST = slice(0, 3), slice(3, 6)  # buffer columns: residual, cos, alpha | d_eef, d_goal, closure


class OnlineFeatures:
    """Push one tick, get xi_t (21,). `reset()` at every episode start."""

    __slots__ = ("time_limit", "delta_actions", "_buf", "_n", "_p", "_first")

    def __init__(self, time_limit: int = TIME_LIMIT_TICKS, delta_actions: bool = False):
        if time_limit <= 0:
            raise ValueError(f"time_limit must be positive, got {time_limit}")
        self.time_limit = time_limit
        self.delta_actions = delta_actions  # actions are increments already (LIBERO): cosine of the actions
        self._buf = np.empty((_CAPACITY, 6))
        self.reset()

    def reset(self) -> None:
        self._n = 0  # ticks pushed this episode (the row position the batch windows count)
        self._p = 0  # next buffer row
        self._first = np.full(3, math.nan)  # the episode's first distances

    def push(
        self,
        frame_index: int,
        state: np.ndarray,
        action_nominal: np.ndarray,
        action_native: np.ndarray,
        alpha: float,
        eef_pos: np.ndarray | None,
        env_state: np.ndarray | None,
        stage: int | None,
        q1: float,
        cf_norm: float,
        closure_error: float = 0.0,
    ) -> np.ndarray:
        """xi_t for this tick. Inputs as float64 arrays; q1 / cf_norm NaN when H1 had no evidence."""
        if self._p == _CAPACITY:  # keep the rows the next tick's windows can reach
            self._buf[: _SPAN - 1] = self._buf[_CAPACITY - _SPAN + 1 :]
            self._p = _SPAN - 1
        row = self._buf[self._p]
        residual = action_native - action_nominal
        if self.delta_actions:
            inc_s, inc_n = action_native, action_nominal
        else:
            inc_s, inc_n = action_native - state, action_nominal - state
        norm_s, norm_n = math.sqrt(inc_s @ inc_s), math.sqrt(inc_n @ inc_n)
        cos = (inc_s @ inc_n) / (norm_s * norm_n) if norm_s > COS_EPS and norm_n > COS_EPS else 0.0
        row[0], row[1], row[2] = math.sqrt(residual @ residual), cos, alpha
        row[_DIST] = _distances(eef_pos, env_state, closure_error)
        if self._n == 0:
            self._first[:] = row[_DIST]
        self._p += 1
        self._n += 1

        xi = np.full(len(FEATURE_NAMES), math.nan)
        xi[0], xi[1] = q1, math.log(cf_norm + CF_LOG_EPS)
        xi[2:5] = row[_DIST]
        xi[5] = frame_index / self.time_limit
        for w, cols in zip(WINDOWS, _MEANS):
            xi[cols] = self._buf[self._p - min(w, self._n) : self._p, _MOTION].mean(axis=0)
        if stage is not None and 0 <= stage < len(STAGES):
            for w, col in zip(WINDOWS, _PROGRESS):
                back = self._first if self._n <= w else self._buf[self._p - 1 - w, _DIST]
                xi[col] = back[stage] - row[3 + stage]  # U_t(r_t) - U_t(r_{t-w}), U = -distance
            xi[_ONEHOT : _ONEHOT + len(STAGES)] = 0.0
            xi[_ONEHOT + stage] = 1.0
        elif stage is not None:  # an unknown code: no one-hot bit set, no stage distance (as in batch)
            xi[_ONEHOT : _ONEHOT + len(STAGES)] = 0.0
        return xi


def _distances(eef_pos: np.ndarray | None, env_state: np.ndarray | None, closure_error: float = 0.0) -> tuple[float, float, float]:
    """dist_obj_eef, dist_obj_goal, |closure_error| (0 on the twin: its task has no articulated object)."""
    if env_state is None:
        return math.nan, math.nan, math.nan
    obj = env_state[0:3]
    to_goal = obj - env_state[3:6]
    to_eef = math.nan if eef_pos is None else math.sqrt(_sq(obj - eef_pos))
    return to_eef, math.sqrt(_sq(to_goal)), abs(float(np.float32(closure_error)))


def _sq(v: np.ndarray) -> float:
    # Left-to-right sum of squares, the order the batch polars expression adds them in.
    return float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
