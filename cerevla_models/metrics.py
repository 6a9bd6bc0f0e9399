"""Evaluation metrics of the paper's Experiments section.

Success with a Wilson interval; paired Recovery / Harm / Net against a reference mode, with an
exact McNemar test and a paired bootstrap interval of the Net; local BR / HR / veto precision on
labelled anchors, with an episode-clustered bootstrap interval; motion smoothness from third
differences.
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


def mcnemar_exact(n01: int, n10: int) -> float:
    """Two-sided exact McNemar p-value of the discordant pairs (n01 recoveries, n10 harms): the
    binomial test of n01 out of n01 + n10 at 1/2; 1.0 with no discordant pair."""
    from scipy.stats import binomtest

    n = int(n01) + int(n10)
    return 1.0 if n == 0 else float(binomtest(int(n01), n, 0.5).pvalue)


BOOTSTRAP_RESAMPLES = 10_000


def paired_net_interval(reference: np.ndarray, method: np.ndarray, level: float = 0.95,
                        resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of Net = 100 (n01 - n10) / n over pairs resampled together
    (seeded: the same outcomes give the same interval)."""
    ref, new = (np.asarray(v, dtype=np.float64) for v in (reference, method))
    if ref.shape != new.shape or ref.size == 0:
        raise ValueError("paired outcomes need two equal, non-empty arrays")
    idx = np.random.default_rng(seed).integers(0, ref.size, size=(resamples, ref.size))
    net = 100.0 * (new[idx] - ref[idx]).mean(axis=1)  # n01 - n10 = sum(new - ref) for 0/1 outcomes
    tail = 100.0 * (1.0 - level) / 2.0
    return float(np.percentile(net, tail)), float(np.percentile(net, 100.0 - tail))


@dataclass(frozen=True, slots=True)
class PairedTest:
    """A method against a reference on the same seeds: R/H/Net, McNemar's p and Net's interval."""

    reference: str
    n: int
    n01: int
    n10: int
    recovery: float
    harm: float
    net: float
    mcnemar_p: float
    net_low: float
    net_high: float

    as_dict = _json_ready


def paired_test(reference: pl.DataFrame, method: pl.DataFrame, name: str, on: str = "seed",
                success: str = "success") -> PairedTest:
    """`paired_recovery_harm` plus the exact McNemar p-value and the bootstrap interval of Net."""
    p = paired_recovery_harm(reference, method, on, success)
    pairs = reference.select(on, pl.col(success).alias("ref")).join(
        method.select(on, pl.col(success).alias("new")), on=on).sort(on)
    low, high = paired_net_interval(pairs["ref"].to_numpy(), pairs["new"].to_numpy())
    return PairedTest(name, p.n, p.n01, p.n10, p.recovery, p.harm, p.net, mcnemar_exact(p.n01, p.n10), low, high)


@dataclass(frozen=True, slots=True)
class LocalMetrics:
    """Local decision quality on labelled anchors (neutral anchors excluded)."""

    n_beneficial: int
    n_harmful: int
    n_vetoed: int  # non-neutral anchors vetoed
    br: float  # beneficial retention: beneficial anchors not vetoed / beneficial anchors
    hr: float  # harmful rejection: harmful anchors vetoed / harmful anchors
    veto_precision: float  # harmful / vetoed, over non-neutral anchors
    # episode-clustered 95 % bootstrap intervals (NaN when the anchors' episodes are not given)
    br_low: float = math.nan
    br_high: float = math.nan
    hr_low: float = math.nan
    hr_high: float = math.nan

    as_dict = _json_ready


def local_decision_metrics(label: np.ndarray, veto: np.ndarray, episode: np.ndarray | None = None) -> LocalMetrics:
    """BR / HR / veto precision; with `episode` (each anchor's episode) also their clustered intervals."""
    label, veto = np.asarray(label), np.asarray(veto, dtype=bool)
    beneficial, harmful = label == 1, label == -1
    kept_beneficial = int((beneficial & ~veto).sum())
    vetoed_harmful = int((harmful & veto).sum())
    vetoed = int((veto & (beneficial | harmful)).sum())
    n_b, n_h = int(beneficial.sum()), int(harmful.sum())
    br, hr = _ratio(kept_beneficial, n_b), _ratio(vetoed_harmful, n_h)
    ci = {} if episode is None else clustered_local_interval(label, veto, episode)
    bounds = {f"{k}_{side}": v[i] for k, v in ci.items() for i, side in enumerate(("low", "high"))}
    return LocalMetrics(n_b, n_h, vetoed, br, hr, _ratio(vetoed_harmful, vetoed), **bounds)


def clustered_local_interval(label: np.ndarray, veto: np.ndarray, episode: np.ndarray, level: float = 0.95,
                             resamples: int = 2_000, seed: int = 0) -> dict[str, tuple[float, float]]:
    """Percentile bootstrap intervals of BR and HR (fractions) with whole episodes resampled: the
    anchors of one episode are correlated, so resampling them one by one would be too narrow."""
    label, veto = np.asarray(label), np.asarray(veto, dtype=bool)
    _, ep = np.unique(np.asarray(episode), return_inverse=True)
    n_ep = int(ep.max()) + 1 if ep.size else 0
    if n_ep == 0:
        return {"br": (math.nan, math.nan), "hr": (math.nan, math.nan)}
    per = np.stack([np.bincount(ep, (label == 1) & ~veto, n_ep), np.bincount(ep, label == 1, n_ep),
                    np.bincount(ep, (label == -1) & veto, n_ep), np.bincount(ep, label == -1, n_ep)], axis=1)
    idx = np.random.default_rng(seed).integers(0, n_ep, size=(resamples, n_ep))
    sums = per[idx].sum(axis=1)  # (resamples, 4)
    tail = 100.0 * (1.0 - level) / 2.0
    out = {}
    for name, (num, den) in {"br": (0, 1), "hr": (2, 3)}.items():
        ratio = sums[:, num] / np.where(sums[:, den] > 0, sums[:, den], np.nan)
        ratio = ratio[np.isfinite(ratio)]
        out[name] = (float(np.percentile(ratio, tail)), float(np.percentile(ratio, 100.0 - tail))) if ratio.size else (
            math.nan, math.nan)
    return out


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
