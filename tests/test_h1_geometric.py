"""The geometric H1 provider on the real twin model: FK, signs, carried object, interface, registry."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from cerevla_data.errors import InputError
from cerevla_data.labels.features import compute_features
from cerevla_data.labels.h1 import GeometricH1, GraspPointFK, H1Provider, make_h1, relations, score_h1
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.scene import build_model
from cerevla_data.sim.tasks.base import APPROACH, CLOSURE, PLACE
from cerevla_data.sim.units import JointUnits

# A posture above the table in follower units, and a joint-space step that moves the grasp point.
STATE = np.array([0.0, -20.0, 20.0, 50.0, 0.0, 30.0], np.float32)
STEP = np.array([4.0, 3.0, -3.0, 2.0, 0.0, 0.0], np.float32)
GOAL = np.array([0.20, 0.17, 0.03])


@pytest.fixture(scope="module")
def twin():
    model = build_model()
    return GeometricH1(model), Kinematics(model), JointUnits.from_model(model)


def fk(twin, units_q: np.ndarray) -> np.ndarray:
    _, kin, units = twin
    return kin.grasp_point(units.to_radians(np.asarray(units_q, np.float32)))


def frames(twin, native: np.ndarray, nominal: np.ndarray, stage: int, obj: np.ndarray) -> pl.DataFrame:
    """One tick at STATE with the grasp point and orange where the twin would report them."""
    return pl.DataFrame(
        {
            "episode_index": [0], "frame_index": [0], "stage": pl.Series([stage], dtype=pl.Int8),
            "state": vec(STATE), "action_nominal": vec(nominal), "action_native": vec(native),
            "eef_pos": vec(fk(twin, STATE)), "env_state": vec(np.r_[obj, GOAL]),
        }
    )


def vec(v: np.ndarray) -> pl.Series:
    return pl.Series([np.asarray(v, np.float32)]).cast(pl.Array(pl.Float32, len(v)))


def h1_of(twin, frame: pl.DataFrame) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    d_nominal, d_native = twin[0].relation_change(frame)
    r = relations(frame["eef_pos"].to_numpy(), frame["env_state"].to_numpy())
    q, cf = score_h1(r, frame["stage"].to_numpy(), d_nominal, d_native)
    return float(q[0]), cf[0], d_nominal[0], d_native[0]


def test_vectorized_fk_matches_mujoco(twin):
    _, kin, _ = twin
    q = np.random.default_rng(0).uniform(-2.0, 2.0, (200, 6))
    np.testing.assert_allclose(GraspPointFK(kin.model)(q), kin.grasp_points(q), atol=1e-12)


def test_approach_toward_is_positive_away_is_negative(twin):
    obj = fk(twin, STATE + 3 * STEP)  # the orange lies further along STEP
    toward, away = frames(twin, STATE + STEP, STATE, APPROACH, obj), frames(twin, STATE - STEP, STATE, APPROACH, obj)
    q_toward, q_away = h1_of(twin, toward)[0], h1_of(twin, away)[0]
    assert q_toward > 0.005 and q_away < -0.005
    # exactly the distance the commanded postures imply, the orange staying put
    expect = np.linalg.norm(obj - fk(twin, STATE)) - np.linalg.norm(obj - fk(twin, STATE + STEP))
    assert q_toward == pytest.approx(expect, abs=1e-9)


def test_identical_actions_give_exactly_zero(twin):
    obj = fk(twin, STATE + 3 * STEP)
    for stage in (APPROACH, PLACE, CLOSURE):
        q, cf, _, _ = h1_of(twin, frames(twin, STATE + STEP, STATE + STEP, stage, obj))
        assert q == 0.0 and not cf.any()
    # the grasp point does not depend on the jaw opening
    gripper_only = STATE + np.array([0, 0, 0, 0, 0, 40], np.float32)
    q, cf, _, _ = h1_of(twin, frames(twin, gripper_only, STATE, APPROACH, obj))
    assert q == 0.0 and not cf.any()


def test_place_carries_the_orange_and_scores_the_goal_distance(twin):
    obj = fk(twin, STATE)  # held between the jaws
    toward_goal = GOAL - obj
    # of +-STEP, the branch whose FK moves the orange toward the goal, and the other one
    candidates = [STATE + STEP, STATE - STEP]
    gains = [toward_goal @ (fk(twin, a) - obj) for a in candidates]
    good, bad = candidates[int(np.argmax(gains))], candidates[int(np.argmin(gains))]
    q, cf, d_nominal, d_native = h1_of(twin, frames(twin, good, STATE, PLACE, obj))
    moved = fk(twin, good) - fk(twin, STATE)
    np.testing.assert_allclose(d_native[0:3], 0.0, atol=1e-15)  # obj - eef unchanged when carried
    np.testing.assert_allclose(d_native[3:6], moved, atol=1e-9)
    assert d_native[6] == 0.0 and not d_nominal.any()
    assert q == pytest.approx(np.linalg.norm(obj - GOAL) - np.linalg.norm(obj + moved - GOAL), abs=1e-9)
    assert q > 0 > h1_of(twin, frames(twin, bad, STATE, PLACE, obj))[0]
    np.testing.assert_allclose(cf, d_native - d_nominal)


def test_approach_leaves_the_orange(twin):
    obj = fk(twin, STATE + 3 * STEP)
    _, cf, _, d_native = h1_of(twin, frames(twin, STATE + STEP, STATE, APPROACH, obj))
    moved = fk(twin, STATE + STEP) - fk(twin, STATE)
    np.testing.assert_allclose(d_native[0:3], -moved, atol=1e-9)
    np.testing.assert_allclose(d_native[3:6], 0.0, atol=1e-15)
    assert np.linalg.norm(cf) == pytest.approx(np.linalg.norm(moved), abs=1e-9)


def test_tick_variant_matches_batch(twin):
    h1 = twin[0]
    frame = frames(twin, STATE + STEP, STATE - STEP, PLACE, fk(twin, STATE))
    row = {c: frame[c].to_numpy()[0] for c in h1.requires}
    h1.reset()
    d_nominal, d_native = h1.relation_change_tick(row)
    h1.record_executed(np.asarray(row["action_native"]))
    batch_nominal, batch_native = h1.relation_change(frame)
    assert np.array_equal(d_nominal, batch_nominal[0]) and np.array_equal(d_native, batch_native[0])
    assert isinstance(h1, H1Provider) and h1.name == "geometric"


def test_features_use_the_provider(twin):
    obj = fk(twin, STATE + 3 * STEP)
    f = compute_features(frames(twin, STATE + STEP, STATE, APPROACH, obj), twin[0])
    assert f["h1_score"].item() == pytest.approx(h1_of(twin, frames(twin, STATE + STEP, STATE, APPROACH, obj))[0])
    moved = np.linalg.norm(fk(twin, STATE + STEP) - fk(twin, STATE))
    assert f["log_cf_relation_norm"].item() == pytest.approx(np.log(moved + 1e-6))


def test_missing_columns_are_a_clear_error(twin):
    frame = frames(twin, STATE, STATE, APPROACH, np.zeros(3)).drop("action_native")
    with pytest.raises(InputError, match="action_native"):
        twin[0].relation_change(frame)


def test_registry():
    assert make_h1("geometric").name == "geometric"
    # "rssm" comes from cerevla_models through an entry point; a missing checkpoint is one line.
    with pytest.raises(InputError, match="/tmp/no-such-rssm"):
        make_h1("rssm:/tmp/no-such-rssm")
    with pytest.raises(InputError, match="unknown H1 provider 'nope'"):
        make_h1("nope")
    with pytest.raises(InputError, match="no argument"):
        make_h1("geometric:x")
