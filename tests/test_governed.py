"""GovernedEvaluator: online features == batch features, the veto, missing evidence.

Its per-tick cost is measured in benchmarks/bench_h5_governor.py (no timing asserts in tests).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from cerevla_data.labels.features import compute_features
from cerevla_data.labels.h1 import GeometricH1
from cerevla_data.rollout.frames import frames_from_runs
from cerevla_data.rollout.runner import Runner
from cerevla_data.runtime.tick import TickInput
from cerevla_data.sim.twin import Twin
from cerevla_data.tables import FEATURE_NAMES
from cerevla_models.consequence import governor as g
from cerevla_models.consequence.evaluator import GovernedEvaluator
from cerevla_models.consequence.governor import GovernorConfig
from cerevla_models.consequence.online_features import OnlineFeatures
from cerevla_models.h5.artifact import H5Scorer, save_h5
from cerevla_models.h5.classifier import H5Classifier

SEEDS = (3, 7)  # one episode of each outcome length: 328 ticks and a 600-tick timeout (windows saturate)
ALWAYS = GovernorConfig(tau1=math.inf, tauK=math.inf, delta=0.0)  # veto every differing tick
NEVER = GovernorConfig(tau1=-math.inf, tauK=-math.inf, delta=0.0)


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


@pytest.fixture(scope="module")
def frames(twin) -> pl.DataFrame:
    return frames_from_runs(twin, SEEDS, "frr")


@pytest.fixture(scope="module")
def h5_path(tmp_path_factory, frames) -> Path:
    """A real fit on the episodes' batch features with a made-up label (the sign of h1_score)."""
    x = compute_features(frames, GeometricH1()).select(FEATURE_NAMES).to_numpy()
    y = np.where(x[:, 0] >= np.median(x[:, 0]), 1, -1)
    return save_h5(H5Classifier(alpha=1.0).fit(x, y), tmp_path_factory.mktemp("h5") / "h5.json")


def ticks(frames: pl.DataFrame, episode: int, *, drop: tuple[str, ...] = ()) -> list[TickInput]:
    ep = frames.filter(pl.col("episode_index") == episode).sort("frame_index")
    out = []
    for r in ep.iter_rows(named=True):
        vec = {k: np.asarray(r[k], np.float64) for k in ("state", "action_nominal", "action_native", "eef_pos", "env_state")}
        opt = {k: (None if k in drop else v) for k, v in (("eef_pos", vec["eef_pos"]), ("env_state", vec["env_state"]),
                                                          ("stage", r["stage"]))}
        out.append(TickInput(frame_index=r["frame_index"], state=vec["state"], action_nominal=vec["action_nominal"],
                             action_native=vec["action_native"], alpha=r["alpha"], plan_age=r["plan_age"], **opt))
    return out


def batch(frames: pl.DataFrame, episode: int) -> np.ndarray:
    f = compute_features(frames.filter(pl.col("episode_index") == episode), GeometricH1())
    return f.select(FEATURE_NAMES).to_numpy()


def online(ev: GovernedEvaluator, inputs: list[TickInput]) -> list:
    ev.reset()
    out = []
    for tick in inputs:
        d = ev.step(tick)
        ev.record_executed(d.action)
        out.append(d)
    return out


def assert_same(got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape
    assert np.array_equal(np.isnan(got), np.isnan(want)), "null pattern differs"
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("episode", range(len(SEEDS)))
def test_online_features_equal_batch(frames, h5_path, episode):
    ev = GovernedEvaluator.load(h5_path, "geometric", NEVER)
    got = np.stack([d.features for d in online(ev, ticks(frames, episode))])
    assert_same(got, batch(frames, episode))
    assert not np.isnan(got).any()


def test_decision_fields_follow_the_equations(frames, h5_path):
    h5 = H5Scorer.load(h5_path)
    ev = GovernedEvaluator(h5, GeometricH1(), GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3))
    decisions = online(ev, ticks(frames, 0))
    xi = np.stack([d.features for d in decisions])
    assert np.allclose([d.qK for d in decisions], h5.score(xi), rtol=0, atol=1e-12)
    assert np.allclose([d.q1 for d in decisions], xi[:, 0])
    assert np.allclose(np.log([d.cf_norm + 1e-6 for d in decisions]), xi[:, 1])
    for d, tick in zip(decisions, ticks(frames, 0)):
        want = d.q1 < 0 and d.qK < 0 and d.cf_norm >= 1e-3 and not np.array_equal(tick.action_native, tick.action_nominal)
        assert d.veto == want  # eq:veto
        assert np.array_equal(d.action, tick.action_nominal if d.veto else tick.action_native)  # eq:governed_action
    assert 0 < sum(d.veto for d in decisions) < len(decisions)


def test_governed_twin_run_records_what_the_evaluator_saw(twin, h5_path):
    """In the loop: the features computed online equal the batch features of the recorded run."""
    ev = GovernedEvaluator.load(h5_path, "geometric", GovernorConfig(tau1=0.0, tauK=0.0, delta=1e-3))
    seen: list = []

    class Recording:
        def reset(self):
            ev.reset()

        def step(self, tick):
            seen.append(ev.step(tick))
            return seen[-1]

        def record_executed(self, action):
            ev.record_executed(action)

    log = Runner(twin, "noisy_expert", evaluator=Recording()).run(3, "cerevla", record=True).log.arrays()
    n = len(seen)
    table = pl.DataFrame({
        "episode_index": np.zeros(n, np.int64), "frame_index": np.arange(n), "alpha": log["alpha"].astype(np.float32),
        "stage": log["stage"].astype(np.int8),
        **{c: pl.Series(c, log[c].astype(np.float32)) for c in ("state", "action_nominal", "action_native", "eef_pos", "env_state")},
    })
    assert_same(np.stack([d.features for d in seen]), batch(table, 0))
    assert np.array_equal(log["action"], np.stack([d.action for d in seen]))
    assert 0 < sum(d.veto for d in seen) < n


def test_missing_env_state_nulls_the_features_and_vetoes_every_correction(frames, h5_path):
    """A real arm without object perception: features null as in batch, the governor falls back to nominal."""
    # Even thresholds that scored evidence never reaches: any finite tau1, tauK and delta veto.
    ev = GovernedEvaluator.load(h5_path, "geometric", GovernorConfig(tau1=-1e9, tauK=-1e9, delta=1e9))
    inputs = ticks(frames, 0, drop=("env_state",))
    decisions = online(ev, inputs)
    want = compute_features(frames.filter(pl.col("episode_index") == 0).drop("env_state"), GeometricH1())
    assert_same(np.stack([d.features for d in decisions]), want.select(FEATURE_NAMES).to_numpy())
    for d, tick in zip(decisions, inputs):
        assert math.isnan(d.q1) and math.isnan(d.qK) and math.isnan(d.cf_norm)
        if np.array_equal(tick.action_native, tick.action_nominal):
            assert d.reason == g.NO_DIFFERENCE and not d.veto
        else:
            assert d.reason == g.VETO_NONFINITE_EVIDENCE and d.veto
            assert np.array_equal(d.action, tick.action_nominal)
    assert all(math.isfinite(d.features[FEATURE_NAMES.index("residual_norm_mean_10")]) for d in decisions)


def test_non_finite_native_executes_nominal(frames, h5_path):
    ev = GovernedEvaluator.load(h5_path, "geometric", NEVER)
    tick = ticks(frames, 0)[40]
    bad = TickInput(**{**{f: getattr(tick, f) for f in TickInput.__dataclass_fields__},
                       "action_native": np.full(6, np.nan)})
    ev.reset()
    d = ev.step(bad)
    assert d.veto and d.reason == g.NATIVE_NONFINITE and np.array_equal(d.action, tick.action_nominal)
    assert d.features[FEATURE_NAMES.index("residual_norm_mean_10")] == 0.0  # the features read a_N for a_S
    assert np.isfinite(d.features).all()


def test_reset_starts_a_fresh_episode(frames, h5_path):
    ev = GovernedEvaluator.load(h5_path, "geometric", ALWAYS)
    online(ev, ticks(frames, 1))
    again = np.stack([d.features for d in online(ev, ticks(frames, 0))])
    fresh = np.stack([d.features for d in online(GovernedEvaluator.load(h5_path), ticks(frames, 0))])
    assert np.array_equal(again, fresh)


def test_bounded_history_matches_batch_past_buffer_compaction():
    """A 2000-tick synthetic episode runs through the buffer compaction several times."""
    rng = np.random.default_rng(0)
    n = 2000
    cols = {k: rng.normal(0, 30, (n, 6)).astype(np.float32) for k in ("state", "action_nominal", "action_native")}
    cols["eef_pos"] = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    cols["env_state"] = rng.uniform(-0.3, 0.3, (n, 6)).astype(np.float32)
    stage = np.repeat(rng.integers(0, 3, n // 100), 100).astype(np.int8)
    alpha = rng.uniform(0, 1, n).astype(np.float32)
    table = pl.DataFrame({"episode_index": np.zeros(n, np.int64), "frame_index": np.arange(n), "alpha": alpha,
                          "stage": stage, **{k: pl.Series(k, v) for k, v in cols.items()}})
    want = compute_features(table, None, time_limit=n).select(FEATURE_NAMES).to_numpy()
    of = OnlineFeatures(time_limit=n)
    v = {k: c.astype(np.float64) for k, c in cols.items()}
    got = np.stack([
        of.push(t, v["state"][t], v["action_nominal"][t], v["action_native"][t], float(alpha[t]),
                v["eef_pos"][t], v["env_state"][t], int(stage[t]), math.nan, math.nan)
        for t in range(n)
    ])
    assert_same(got, want)
