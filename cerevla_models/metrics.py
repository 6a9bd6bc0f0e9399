"""Evaluation metrics of the paper's Experiments section.

Success with a Wilson interval; paired Recovery / Harm / Net against a reference mode;
local BR / HR / veto precision on labelled anchors; motion smoothness from third differences.
Undefined ratios (an empty denominator) are NaN; `as_dict` turns them into None for JSON.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import polars as pl

Z95 = 1.959963984540054  # two-sided 95% normal quantile


def _json_ready(obj) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(obj).items()}


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


@dataclass(frozen=True, slots=True)
class SuccessRate:
    n: int
    successes: int
    rate: float
    low: float  # Wilson 95% interval
    high: float

    as_dict = _json_ready


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval: sensible at 0/n and n/n, unlike the normal approximation."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def success_rate(success: Sequence[bool] | np.ndarray) -> SuccessRate:
    outcome = np.asarray(success, dtype=bool)
    k, n = int(outcome.sum()), outcome.size
    return SuccessRate(n, k, _ratio(k, n), *wilson_interval(k, n))


@dataclass(frozen=True, slots=True)
class PairedOutcome:
    """Counts n_ij of (reference, method) outcomes; R, H, Net in percent / percentage points."""

    n: int
    n00: int
    n01: int
    n10: int
    n11: int
    recovery: float
    harm: float
    net: float

    as_dict = _json_ready


def paired_recovery_harm(
    reference: pl.DataFrame, method: pl.DataFrame, on: str | Sequence[str] = "seed", success: str = "success"
) -> PairedOutcome:
    """R = 100 n01/n, H = 100 n10/n, Net = R - H over episodes matched by `on` (e.g. seed).

    Raises ValueError when the two modes did not run the same set of seeds, or a seed repeats:
    a paired comparison over unmatched initial conditions is meaningless.
    """
    keys = [on] if isinstance(on, str) else list(on)
    for name, table in (("reference", reference), ("method", method)):
        if table.select(keys).is_duplicated().any():
            raise ValueError(f"{name} has repeated {keys} values; pairing needs one episode per key")
    only_ref = reference.select(keys).join(method.select(keys), on=keys, how="anti")
    only_new = method.select(keys).join(reference.select(keys), on=keys, how="anti")
    if only_ref.height or only_new.height:
        raise ValueError(
            f"seeds do not match between modes: {only_ref.height} only in reference "
            f"(e.g. {only_ref.rows()[:3]}), {only_new.height} only in method (e.g. {only_new.rows()[:3]})"
        )
    pairs = reference.select(*keys, pl.col(success).alias("ref")).join(
        method.select(*keys, pl.col(success).alias("new")), on=keys
    )
    if pairs.select(pl.any_horizontal(pl.col("ref", "new").is_null()).any()).item():
        raise ValueError(f"null {success!r} outcome in a paired episode")
    counts = pairs.select(
        *(
            ((pl.col("ref") == bool(i)) & (pl.col("new") == bool(j))).sum().alias(f"n{i}{j}")
            for i in (0, 1)
            for j in (0, 1)
        )
    ).row(0, named=True)
    n = pairs.height
    recovery, harm = 100 * _ratio(counts["n01"], n), 100 * _ratio(counts["n10"], n)
    return PairedOutcome(n=n, **counts, recovery=recovery, harm=harm, net=recovery - harm)


@dataclass(frozen=True, slots=True)
class LocalMetrics:
    """Local decision quality on labelled anchors (neutral anchors excluded)."""

    n_beneficial: int
    n_harmful: int
    n_vetoed: int  # non-neutral anchors vetoed
    br: float  # beneficial retention: beneficial anchors not vetoed / beneficial anchors
    hr: float  # harmful rejection: harmful anchors vetoed / harmful anchors
    veto_precision: float  # harmful / vetoed, over non-neutral anchors

    as_dict = _json_ready


def local_decision_metrics(label: np.ndarray, veto: np.ndarray) -> LocalMetrics:
    label, veto = np.asarray(label), np.asarray(veto, dtype=bool)
    beneficial, harmful = label == 1, label == -1
    kept_beneficial = int((beneficial & ~veto).sum())
    vetoed_harmful = int((harmful & veto).sum())
    vetoed = int((veto & (beneficial | harmful)).sum())
    n_b, n_h = int(beneficial.sum()), int(harmful.sum())
    br, hr = _ratio(kept_beneficial, n_b), _ratio(vetoed_harmful, n_h)
    return LocalMetrics(n_b, n_h, vetoed, br, hr, _ratio(vetoed_harmful, vetoed))


def _d3_rms(x: np.ndarray, axis_norm: bool) -> float:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.shape[0] < 4:
        return math.nan  # a third difference needs four samples
    d3 = np.diff(x, n=3, axis=0)
    sq = (d3 * d3).sum(axis=1) if axis_norm else d3 * d3
    return float(np.sqrt(sq.mean()))


def action_d3_rms(actions: np.ndarray) -> float:
    """RMS over all elements of the third finite difference of a (T, D) action sequence.

    No time scaling (the paper's "Action D3"): each command dimension contributes equally.
    """
    return _d3_rms(actions, axis_norm=False)


def eef_jerk_rms(positions: np.ndarray, dt: float) -> float:
    """RMS over time of the jerk magnitude ``|Delta^3 p_t| / dt^3`` of a (T, 3) EEF path."""
    return _d3_rms(positions, axis_norm=True) / dt**3


# -- real-robot metrics (paper, Table III) ---------------------------------------------------
ARM = slice(0, 5)  # the five arm joints (the gripper is left out of the motion metrics)


def command_jerk_proxy(commands: np.ndarray) -> float:
    """RMS third finite difference of the arm's commands (T, A): every component but the last, the
    gripper's (the SO-101's five joints; LIBERO's six OSC deltas), per tick, no time scaling."""
    return _d3_rms(np.asarray(commands)[:, :-1], axis_norm=False)


def acceleration_rms(positions_rad: np.ndarray, timestamps: np.ndarray) -> float:
    """Time-weighted RMS of the measured arm-joint acceleration magnitude (rad/s^2).

    Velocity and acceleration come from the measured positions (T, 6) in radians and their
    physical timestamps (T,) by finite differences on the real (uneven) time grid; each
    acceleration sample is weighted by the time it spans.
    """
    q = np.asarray(positions_rad, dtype=np.float64)[:, ARM]
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) < 3:
        return math.nan
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError("timestamps must increase")
    v = np.diff(q, axis=0) / dt[:, None]
    span = 0.5 * (dt[1:] + dt[:-1])  # the time between two velocity samples
    a = np.diff(v, axis=0) / span[:, None]
    return float(np.sqrt((np.einsum("ij,ij->i", a, a) * span).sum() / span.sum()))


def execution_span(timestamps: np.ndarray) -> float:
    """Seconds from the first to the last recorded tick."""
    t = np.asarray(timestamps, dtype=np.float64)
    return float(t[-1] - t[0]) if len(t) else math.nan
