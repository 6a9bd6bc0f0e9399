"""Governor (eq:veto, eq:governed_action) and the threshold chooser."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cerevla_models.consequence import governor as g
from cerevla_models.consequence.governor import Governor, GovernorConfig, veto_mask
from cerevla_models.consequence.thresholds import choose_thresholds
from cerevla_models.metrics import local_decision_metrics

CFG = GovernorConfig(tau1=0.0, tauK=0.0, delta=0.1, d_min=1e-3)
A_N = np.zeros(6)
A_S = np.full(6, 0.01)
BIG_CF = np.array([0.3, 0.0, 0.0])  # ||dr_CF|| = 0.3 >= delta
SMALL_CF = np.array([0.05, 0.0, 0.0])


@pytest.fixture
def gov() -> Governor:
    return Governor(CFG)


def test_veto_needs_every_factor(gov):
    d = gov.decide(A_N, A_S, -1.0, -1.0, BIG_CF)
    assert d.veto and d.action is A_N and d.reason == g.VETO
    for q1, qK, cf in [(0.5, -1, BIG_CF), (-1, 0.5, BIG_CF), (-1, -1, SMALL_CF)]:
        d = gov.decide(A_N, A_S, q1, qK, cf)
        assert not d.veto and d.action is A_S and d.reason == g.RETAIN


def test_threshold_edges(gov):
    assert not gov.decide(A_N, A_S, 0.0, -1.0, BIG_CF).veto  # q < tau is strict
    assert gov.decide(A_N, A_S, -1.0, -1.0, np.array([0.1])).veto  # ||dr|| >= delta is not


def test_no_difference_means_no_veto(gov):
    same = A_N + 1e-4  # ||a_S - a_N|| = 2.4e-4 <= d_min
    d = gov.decide(A_N, same, -1.0, -1.0, BIG_CF)
    assert not d.veto and d.action is same and d.reason == g.NO_DIFFERENCE


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_native_falls_back_to_nominal(gov, bad):
    a_s = A_S.copy()
    a_s[2] = bad
    d = gov.decide(A_N, a_s, 5.0, 5.0, SMALL_CF)  # evidence says retain; still nominal
    assert d.veto and d.action is A_N and d.reason == g.NATIVE_NONFINITE


def test_nonfinite_evidence_reads_as_worst_case(gov):
    # a NaN gate fires; the veto then rests on the finite terms
    d = gov.decide(A_N, A_S, math.nan, -1.0, BIG_CF)
    assert d.veto and d.action is A_N and d.reason == g.VETO_NONFINITE_EVIDENCE
    d = gov.decide(A_N, A_S, -1.0, math.inf, BIG_CF)  # +inf margin is not "very beneficial"
    assert d.veto and d.reason == g.VETO_NONFINITE_EVIDENCE
    d = gov.decide(A_N, A_S, -1.0, -1.0, np.array([np.nan, 0.0]))
    assert d.veto and d.reason == g.VETO_NONFINITE_EVIDENCE
    d = gov.decide(A_N, A_S, math.nan, 0.5, BIG_CF)  # H5 clears the residual on its own
    assert not d.veto and d.action is A_S and d.reason == g.RETAIN_NONFINITE_EVIDENCE


def test_decide_agrees_with_veto_mask():
    rng = np.random.default_rng(0)
    gov = Governor(CFG)
    n = 500
    q1, qK = rng.normal(size=n), rng.normal(size=n)
    q1[::17], qK[::23] = np.nan, np.inf
    cf = rng.normal(scale=0.1, size=(n, 3))
    a_s = A_N + rng.normal(scale=2e-3, size=(n, 6))
    decided = np.array([gov.decide(A_N, a_s[i], q1[i], qK[i], cf[i]).veto for i in range(n)])
    differs = np.linalg.norm(a_s - A_N, axis=1) > CFG.d_min
    np.testing.assert_array_equal(decided, veto_mask(CFG, q1, qK, np.linalg.norm(cf, axis=1), differs))
    assert 0 < decided.sum() < n


def _anchors(n: int = 600, seed: int = 1):
    rng = np.random.default_rng(seed)
    label = rng.choice([-1, 0, 1], p=[0.3, 0.15, 0.55], size=n)
    harm = label == -1
    q1 = rng.normal(size=n) - 0.8 * harm
    qK = rng.normal(size=n) - 1.0 * harm
    log_cf = rng.normal(-3, 1, size=n) + 0.5 * harm
    return label, q1, qK, log_cf


@pytest.mark.parametrize("min_br", [0.8, 0.95, 1.0])
@pytest.mark.parametrize("row", ["cerevla", "h1_only", "h5_only", "h1_h5"])
def test_choose_thresholds_is_grid_optimal_per_row_without_open_values(min_br, row):
    """Each Table II row is searched over the terms it applies, none of them at its open value
    (tau = inf, delta = 0); the terms it leaves out stay open."""
    from cerevla_data.runtime.modes import CF, H1, H5, MODES

    gates = MODES[row].gates
    label, q1, qK, log_cf = _anchors()
    points = 6
    choice = choose_thresholds(label, q1, qK, log_cf, min_br=min_br, points=points, d_min=0.01, gates=gates)
    m, c = choice.metrics, choice.config
    assert m.br >= min_br and c.d_min == 0.01
    assert math.isfinite(c.tau1) == (H1 in gates) and math.isfinite(c.tauK) == (H5 in gates)
    assert (c.delta > 0) == (CF in gates)
    veto = veto_mask(c, q1, qK, np.exp(log_cf), gates=gates)
    assert m == local_decision_metrics(label, veto)  # reported = what the governor does
    # brute force over the same candidates with the governor's own rule
    active = label != 0

    def grid(v, applied, open_value):
        return np.unique(np.quantile(v[active], np.linspace(0, 1, points))) if applied else [open_value]

    best = 0.0
    for t1, tk, ld in itertools.product(grid(q1, H1 in gates, np.inf), grid(qK, H5 in gates, np.inf),
                                        grid(log_cf, CF in gates, -np.inf)):
        cfg = GovernorConfig(t1, tk, float(np.exp(ld)))
        r = local_decision_metrics(label, veto_mask(cfg, q1, qK, np.exp(log_cf), gates=gates))
        if r.br >= min_br:
            best = max(best, r.hr)
    assert m.hr == pytest.approx(best)
    if min_br == 1.0:
        assert m.br == 1.0
    # the candidates: the choice first, then the best at stricter BR floors, each meeting its floor
    alts = choice.alternatives
    assert alts[0].config == c and all(a.metrics.br >= a.br_floor - 1e-12 for a in alts)
    assert [a.br_floor for a in alts] == sorted(a.br_floor for a in alts)
    assert len({a.config for a in alts}) == len(alts)


def test_choose_thresholds_needs_both_classes():
    label, q1, qK, log_cf = _anchors()
    with pytest.raises(ValueError, match="beneficial and harmful"):
        choose_thresholds(np.where(label == -1, 0, label), q1, qK, log_cf)


@pytest.mark.parametrize("row", ["cerevla", "h1_only", "h5_only"])
def test_choose_thresholds_reads_non_finite_evidence_as_the_governor_does(row):
    """Anchors whose object was unseen carry NaN evidence: the choice stays finite and its
    reported metrics are what the governor (which vetoes on such evidence) does with it."""
    from cerevla_data.runtime.modes import MODES

    gates = MODES[row].gates
    label, q1, qK, log_cf = _anchors()
    q1[::41], qK[::37], log_cf[::43] = np.nan, np.nan, np.nan
    choice = choose_thresholds(label, q1, qK, log_cf, min_br=0.9, points=6, gates=gates)
    c = choice.config
    assert not any(math.isnan(v) for v in (c.tau1, c.tauK, c.delta))
    assert choice.metrics == local_decision_metrics(label, veto_mask(c, q1, qK, np.exp(log_cf), gates=gates))
    assert choice.metrics.br >= 0.9
