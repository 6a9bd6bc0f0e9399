"""VLA-Corrector's threshold machine against the original's own output: 428 error sequences
(28 hand-made, 400 random; cooldown 10 and 0) with the ticks where the original fires and where
its alert clears, and its T_on per tick for the hand-made ones
(`shared/fixtures/vla_corrector/detector_golden.json`, computed with the original's code and
defaults). Each of ten wrong machines must fail it, so the test can tell."""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from cerevla_data.runtime.vla_corrector import DetectorConfig, ErrorDetector

GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "vla_corrector" / "detector_golden.json"
# The original's published defaults (RobustThresholdState; cooldown from its evaluation command).
PUBLISHED = {"window_size": 15, "base_noise_floor": 0.25, "bootstrap_initial_threshold": 10.0,
             "bootstrap_queue_size": 15, "ewma_alpha": 0.35, "k_on": 3.0, "k_off": 2.0, "trigger_margin": 0.02,
             "jump_trigger": 0.06, "trigger_consecutive_steps": 5, "reset_consecutive_steps": 5, "cooldown_steps": 10,
             "hard_retrigger_margin": 0.08, "hard_retrigger_consecutive_steps": 3}


@pytest.fixture(scope="module")
def cases() -> list[dict]:
    cases = json.loads(GOLDEN.read_text())["cases"]
    assert len(cases) == 428
    return cases


def run(detector: ErrorDetector, errors) -> dict:
    """Fire ticks, clear ticks (the alert goes off on that value) and T_on after each value."""
    fire, clear, t_on = [], [], []
    for tick, e in enumerate(errors):
        alerted = detector.alert
        if detector.update(math.nan if e is None else float(e)):
            fire.append(tick)
        if alerted and not detector.alert:
            clear.append(tick)
        t_on.append(detector.t_on)
    return {"fire_ticks": fire, "clear_ticks": clear, "t_on": t_on}


def differs(case: dict, make) -> bool:
    """Whether `make(cfg)`'s machine fires, clears or thresholds otherwise than the original."""
    got = run(make(DetectorConfig(cooldown_steps=case["cooldown_steps"])), case["errors"])
    if got["fire_ticks"] != case["fire_ticks"] or got["clear_ticks"] != case["clear_ticks"]:
        return True
    if "t_on" not in case:
        return False
    # null where the input is NaN: the original reports no threshold there
    want = np.array([np.nan if t is None else t for t in case["t_on"]])
    known = np.isfinite(want)
    return not np.allclose(np.array(got["t_on"])[known], want[known], rtol=0, atol=1e-6)


def test_defaults_are_the_published_ones():
    assert {f.name: f.default for f in fields(DetectorConfig)} == PUBLISHED


def test_fires_and_clears_on_the_originals_ticks(cases):
    assert [f"{c['name']} (cooldown {c['cooldown_steps']})" for c in cases if differs(c, ErrorDetector)] == []
    assert sum(bool(c["fire_ticks"]) for c in cases) > 100  # the golden data exercises firing


class NoHistoryClipping(ErrorDetector):
    def _history_value(self, ebar: float, on: float) -> float:
        return ebar


class MeanInsteadOfMedian(ErrorDetector):
    def _thresholds(self, values) -> tuple[float, float]:
        q = np.asarray(values, dtype=np.float64)
        med = float(q.mean())
        mad = max(float(np.median(np.abs(q - med))), 1e-6)
        on = max(self.cfg.base_noise_floor, med + self.cfg.k_on * mad)
        return on, min(on, max(self.cfg.base_noise_floor, med + self.cfg.k_off * mad))


def _config(**change):
    return lambda cfg: ErrorDetector(replace(cfg, **change))


MUTANTS = {
    "k_on x 3": _config(k_on=9.0),
    "no noise floor": _config(base_noise_floor=0.0),
    "no history clipping while alerted": NoHistoryClipping,
    "EWMA alpha 0.9": _config(ewma_alpha=0.9),
    "no EWMA": _config(ewma_alpha=1.0),
    "no jump rule": _config(jump_trigger=math.inf),
    "persist 4": _config(trigger_consecutive_steps=4),
    "reset 3": _config(reset_consecutive_steps=3),
    "no hard re-fire": _config(hard_retrigger_margin=math.inf),
    "mean for median": MeanInsteadOfMedian,
}


@pytest.mark.parametrize("name", MUTANTS)
def test_a_wrong_machine_fails_the_golden_data(cases, name):
    assert any(differs(c, MUTANTS[name]) for c in cases), f"mutant {name!r} passes the golden test"
