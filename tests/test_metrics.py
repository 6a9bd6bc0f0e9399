"""Metrics against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest

from cerevla_models.metrics import (
    action_d3_rms,
    eef_jerk_rms,
    local_decision_metrics,
    paired_recovery_harm,
    success_rate,
    wilson_interval,
)


def test_wilson_7_of_10():
    # Hand computation, z = 1.96: centre (0.7 + 0.19208) / 1.38416 = 0.64449,
    # half 1.96 * sqrt(0.021 + 0.009604) / 1.38416 = 0.24772 -> [0.39677, 0.89220]
    rate = success_rate([True] * 7 + [False] * 3)
    assert (rate.n, rate.successes, rate.rate) == (10, 7, 0.7)
    assert rate.low == pytest.approx(0.39677, abs=2e-5)
    assert rate.high == pytest.approx(0.89220, abs=2e-5)
    # independently: the bounds are the roots p of (0.7 - p)^2 = z^2 p (1 - p) / n
    z2 = 1.959963984540054**2
    roots = np.sort(np.roots([1 + z2 / 10, -(1.4 + z2 / 10), 0.49]))
    np.testing.assert_allclose([rate.low, rate.high], roots, rtol=1e-12)


def test_wilson_edges():
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0) and 0.25 < hi < 0.35  # 0.2775 for 0/10
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and 0.65 < lo < 0.75
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    assert success_rate([]).as_dict()["rate"] is None


def test_paired_recovery_harm_by_hand():
    ref = pl.DataFrame({"seed": range(8), "success": [0, 0, 0, 1, 1, 1, 1, 0]}).cast({"success": pl.Boolean})
    # method rows in another order: seeds 0, 1 recover (n01 = 2), seed 3 is harmed (n10 = 1)
    new = pl.DataFrame({"seed": range(7, -1, -1), "success": [0, 1, 1, 1, 0, 0, 1, 1]}).cast({"success": pl.Boolean})
    out = paired_recovery_harm(ref, new)
    assert (out.n, out.n00, out.n01, out.n10, out.n11) == (8, 2, 2, 1, 3)
    assert out.recovery == 25.0 and out.harm == 12.5 and out.net == 12.5
    # Net is the paired success difference in points: 100 * (5 - 4) / 8
    assert out.net == pytest.approx(100 * (new["success"].sum() - ref["success"].sum()) / 8)


def test_paired_needs_matching_seeds():
    ref = pl.DataFrame({"seed": [0, 1, 2], "success": [True, False, True]})
    with pytest.raises(ValueError, match="seeds do not match"):
        paired_recovery_harm(ref, ref.filter(pl.col("seed") != 2))
    with pytest.raises(ValueError, match="seeds do not match"):
        paired_recovery_harm(ref, ref.with_columns(seed=pl.col("seed") + 1))
    with pytest.raises(ValueError, match="repeated"):
        paired_recovery_harm(ref, pl.concat([ref, ref.head(1)]))
    keyed = ref.with_columns(task=pl.lit("t"))
    assert paired_recovery_harm(keyed, keyed, on=["task", "seed"]).net == 0.0


def test_local_decision_metrics_by_hand():
    label = np.array([1, 1, 1, -1, -1, 0, 0])
    veto = np.array([0, 1, 0, 1, 0, 1, 0], dtype=bool)
    m = local_decision_metrics(label, veto)
    # beneficial kept 2/3, harmful vetoed 1/2, vetoed non-neutral {+1, -1}: precision 1/2
    assert (m.n_beneficial, m.n_harmful, m.n_vetoed) == (3, 2, 2)
    assert m.br == pytest.approx(2 / 3) and m.hr == 0.5 and m.veto_precision == 0.5
    none_vetoed = local_decision_metrics(label, np.zeros(7, dtype=bool))
    assert none_vetoed.br == 1.0 and none_vetoed.hr == 0.0 and none_vetoed.as_dict()["veto_precision"] is None


def test_motion_third_differences():
    t = np.arange(12, dtype=np.float64)
    # third difference of t^3 on a unit grid is 6 everywhere
    actions = np.column_stack([t**3, 2 * t**3])
    assert action_d3_rms(actions) == pytest.approx(math.sqrt((6**2 + 12**2) / 2))
    dt = 0.05
    pos = np.column_stack([(t * dt) ** 3, 2 * (t * dt) ** 3, np.zeros_like(t)])
    # Delta^3 = 6 dt^3 and 12 dt^3 per axis; divided by dt^3 the jerk magnitude is sqrt(36 + 144)
    assert eef_jerk_rms(pos, dt) == pytest.approx(math.sqrt(180))
    assert action_d3_rms(t[:, None] * 0.3 + 1) == pytest.approx(0.0, abs=1e-12)  # linear: smooth
    assert math.isnan(action_d3_rms(actions[:3]))


# -- real-robot metrics (Table III) ---------------------------------------------------------
def test_acceleration_rms_recovers_a_constant_acceleration_on_an_uneven_clock():
    from cerevla_models.metrics import acceleration_rms

    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.03, 0.04, 60))  # ~28.5 Hz with jitter, as a real loop
    a = np.array([0.5, -1.0, 2.0, 0.0, 1.0, 9.0])  # rad/s^2; the gripper (last) is left out
    q = 0.5 * a * t[:, None] ** 2
    assert acceleration_rms(q, t) == pytest.approx(np.linalg.norm(a[:5]), rel=1e-9)
    assert acceleration_rms(q + 3.0 * t[:, None], t) == pytest.approx(np.linalg.norm(a[:5]), rel=1e-9)  # + velocity
    with pytest.raises(ValueError):
        acceleration_rms(q, t[::-1])


def test_command_jerk_proxy_reads_the_five_arm_joints():
    from cerevla_models.metrics import command_jerk_proxy

    k = np.arange(20.0)
    commands = np.zeros((20, 6))
    commands[:, 0] = k**3  # third difference 6 everywhere
    commands[:, 5] = 1e6 * k**3  # the gripper does not count
    assert command_jerk_proxy(commands) == pytest.approx(6.0 / np.sqrt(5))  # RMS over 5 joints x ticks


def test_mcnemar_exact_by_hand():
    from cerevla_models.metrics import mcnemar_exact

    assert mcnemar_exact(8, 1) == pytest.approx(2 * (1 + 9) / 2**9)  # 2 P(X <= 1), X ~ Bin(9, 1/2)
    assert mcnemar_exact(1, 8) == pytest.approx(mcnemar_exact(8, 1))
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(10, 0) == pytest.approx(2 / 2**10)


def test_paired_net_interval_on_hand_made_pairs():
    from cerevla_models.metrics import paired_net_interval

    same = np.array([1, 0, 1, 1, 0], dtype=bool)
    assert paired_net_interval(same, same) == (0.0, 0.0)  # no discordant pair: no spread
    assert paired_net_interval(np.zeros(6, bool), np.ones(6, bool)) == (100.0, 100.0)
    ref = np.r_[np.zeros(20, bool), np.ones(20, bool)]
    new = np.r_[np.ones(10, bool), np.zeros(10, bool), np.ones(20, bool)]  # 10 recovered, none harmed: Net +25
    low, high = paired_net_interval(ref, new)
    assert 0.0 < low < 25.0 < high <= 50.0
    assert (low, high) == paired_net_interval(ref, new)  # seeded
    with pytest.raises(ValueError):
        paired_net_interval(ref, new[:-1])


def test_paired_test_reports_the_pairing():
    from cerevla_models.metrics import paired_test

    ref = pl.DataFrame({"seed": [0, 1, 2, 3], "success": [True, False, False, True]})
    new = pl.DataFrame({"seed": [3, 2, 1, 0], "success": [True, True, True, False]})  # order must not matter
    t = paired_test(ref, new, "frr_mod")
    assert (t.n01, t.n10, t.net) == (2, 1, 25.0)
    assert t.mcnemar_p == pytest.approx(1.0) and t.net_low <= 25.0 <= t.net_high


def test_clustered_local_interval_resamples_whole_episodes():
    from cerevla_models.metrics import clustered_local_interval

    # episode 0: every beneficial anchor kept; episode 1: every one vetoed -> BR anywhere in [0, 1]
    label = np.array([1, 1, 1, -1, 1, 1, 1, -1])
    veto = np.array([0, 0, 0, 1, 1, 1, 1, 1], dtype=bool)
    ci = clustered_local_interval(label, veto, np.repeat([0, 1], 4))
    assert ci["br"] == (0.0, 1.0) and ci["hr"] == (1.0, 1.0)
    m = local_decision_metrics(label, veto, np.repeat([0, 1], 4))
    assert (m.br_low, m.br_high, m.br) == (0.0, 1.0, 0.5)
    # the same anchors as eight one-anchor episodes: a narrower BR interval
    narrow = clustered_local_interval(label, veto, np.arange(8))
    assert narrow["br"][1] - narrow["br"][0] < 1.0
