"""The eq:veto terms each governed mode applies (Table II ablations), with the non-finite reading."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from cerevla_data.runtime.modes import CF, GATES, H1, H5, MODES
from cerevla_models.consequence import governor as g
from cerevla_models.consequence.governor import Governor, GovernorConfig, veto_mask

CFG = GovernorConfig(tau1=0.0, tauK=0.0, delta=0.1, d_min=1e-3)
A_N, A_S = np.zeros(6), np.full(6, 0.01)
LOW, HIGH = -1.0, 1.0  # below / above tau
BIG, SMALL = np.array([0.3]), np.array([0.05])  # ||dr_CF|| above / below delta


def _veto(gates, q1, qK, cf) -> bool:
    return Governor(CFG, gates).decide(A_N, A_S, q1, qK, cf).veto


@pytest.mark.parametrize("mode", ["h1_only", "h5_only", "h1_h5", "cerevla"])
def test_each_mode_vetoes_exactly_when_its_terms_all_fire(mode):
    gates = MODES[mode].gates
    for q1, qK, cf in itertools.product((LOW, HIGH), (LOW, HIGH), (BIG, SMALL)):
        fires = {H1: q1 < 0, H5: qK < 0, CF: cf[0] >= 0.1}
        assert _veto(gates, q1, qK, cf) == all(fires[t] for t in gates), (mode, q1, qK, cf)


def test_terms_left_out_are_ignored_even_when_non_finite():
    # h5_only: no perception (q1 and dr_CF NaN) leaves the H5 decision alone and unflagged
    d = Governor(CFG, (H5,)).decide(A_N, A_S, math.nan, HIGH, np.array([math.nan]))
    assert not d.veto and d.reason == g.RETAIN
    d = Governor(CFG, (H1, CF)).decide(A_N, A_S, LOW, math.nan, BIG)
    assert d.veto and d.reason == g.VETO


def test_terms_in_use_read_non_finite_as_the_worst_case():
    d = Governor(CFG, (H5,)).decide(A_N, A_S, HIGH, math.nan, BIG)
    assert d.veto and d.reason == g.VETO_NONFINITE_EVIDENCE
    d = Governor(CFG, (H1, H5)).decide(A_N, A_S, math.nan, HIGH, BIG)
    assert not d.veto and d.reason == g.RETAIN_NONFINITE_EVIDENCE


def test_d_always_applies():
    for gates in ((H5,), (H1, CF), GATES):
        d = Governor(CFG, gates).decide(A_N, A_N + 1e-5, LOW, LOW, BIG)
        assert not d.veto and d.reason == g.NO_DIFFERENCE


@pytest.mark.parametrize("gates", [(H1, CF), (H5,), (H1, H5), GATES])
def test_vectorized_rule_matches_decide(gates):
    rng = np.random.default_rng(3)
    n = 400
    q1, qK, cf = rng.normal(size=n), rng.normal(size=n), np.abs(rng.normal(0.1, 0.1, size=n))
    for x in (q1, qK, cf):
        x[rng.random(n) < 0.1] = np.nan
    mask = veto_mask(CFG, q1, qK, cf, gates=gates)
    one = [Governor(CFG, gates).decide(A_N, A_S, a, b, np.array([c])).veto for a, b, c in zip(q1, qK, cf)]
    np.testing.assert_array_equal(mask, one)
    assert 0 < mask.sum() < n


def test_unknown_or_repeated_gates_are_refused():
    for bad in (("h2",), (H1, H1)):
        with pytest.raises(ValueError, match="gates"):
            Governor(CFG, bad)
