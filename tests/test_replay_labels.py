"""Labels on hand-built cases (eq:h5_oracle): the sign follows the stage's utility at t+K."""

from __future__ import annotations

import numpy as np
import pytest

from cerevla_data.labels.replay import LabelConfig, Replayer, label_episode
from cerevla_data.sim.kinematics import Kinematics
from cerevla_data.sim.tasks.base import APPROACH, PLACE

K = 5


@pytest.fixture(scope="module")
def rep() -> Replayer:
    return Replayer("so101_orange_basket")


def _prefix_toward(rep: Replayer, target: np.ndarray) -> np.ndarray:
    """K actions (follower units) holding the IK posture that puts the grasp point at `target`."""
    tw = rep.twin
    q = Kinematics(tw.model).solve(target, tw.units.to_radians(tw.observe().joints))
    return np.repeat(tw.units.from_radians(q)[None], K, axis=0)


def _episode(rep: Replayer, native: np.ndarray, nominal: np.ndarray) -> dict[str, np.ndarray]:
    state = rep.twin.physics.get_state()
    return {"sim_state": np.repeat(state[None], K, axis=0), "action_native": native, "action_nominal": nominal}


def _prefixes(rep: Replayer, seed: int):
    """(obs, toward, away, hold): prefixes moving the grasp point halfway to / from the orange in x-y."""
    obs = rep.twin.reset(seed)
    eef, orange = obs.eef_pos, obs.env_state[:3]
    toward = _prefix_toward(rep, eef + 0.5 * (orange - eef) * [1, 1, 0])
    away = _prefix_toward(rep, eef - 0.5 * (orange - eef) * [1, 1, 0])
    hold = np.repeat(obs.joints[None], K, axis=0)
    rep.twin.reset(seed)  # labelling starts from the episode's first state
    return obs, toward, away, hold


def _label(rep, native, nominal, stage, eps=1e-3):
    ep = _episode(rep, native, nominal)
    return label_episode(rep, ep, np.array([0]), np.array([stage]), LabelConfig(k=K, eps=eps))


def test_toward_the_orange_is_plus_one_and_away_is_minus_one(rep):
    obs, toward, away, hold = _prefixes(rep, 0)
    orange = obs.env_state[:3]
    assert _label(rep, toward, hold, APPROACH)["label"][0] == 1
    assert _label(rep, away, hold, APPROACH)["label"][0] == -1
    out = _label(rep, hold, hold, APPROACH)
    assert out["label"][0] == 0 and out["delta_u"][0] == 0.0
    assert out["u_native"][0] == pytest.approx(-np.linalg.norm(orange - rep.twin.observe().eef_pos), abs=0.02)


def test_place_stage_scores_the_orange_basket_distance(rep):
    # The orange lies on the table: moving the gripper changes nothing about orange-goal,
    # so under a (frozen) place stage the same prefixes are neutral.
    obs, toward, _, hold = _prefixes(rep, 0)
    orange = obs.env_state[:3]
    out = _label(rep, toward, hold, PLACE)
    goal = obs.env_state[3:6]
    assert out["label"][0] == 0
    assert out["u_native"][0] == pytest.approx(-np.linalg.norm(orange - goal), abs=1e-3)


def test_stage_stays_frozen_at_the_anchor(rep):
    """Same branches, stage given at the anchor decides the utility, not the branch's end state."""
    _, toward, _, hold = _prefixes(rep, 1)
    a = _label(rep, toward, hold, APPROACH)
    p = _label(rep, toward, hold, PLACE)
    assert a["delta_u"][0] > 1e-3 and abs(p["delta_u"][0]) < 1e-3


def test_dead_band(rep):
    _, toward, _, hold = _prefixes(rep, 0)
    big = _label(rep, toward, hold, APPROACH, eps=10.0)
    assert big["label"][0] == 0 and big["delta_u"][0] > 0


# -- the rollout kernel against the Python path ------------------------------------------------

@pytest.fixture(scope="module")
def recorded():
    """Anchor inputs (X_t, native, nominal, stage) of two recorded twin episodes."""
    from cerevla_data.labels.anchors import select_anchors
    from cerevla_data.labels.job import anchor_batch, anchor_groups, partition_episodes
    from cerevla_data.rollout.frames import frames_from_runs
    from cerevla_data.sim.twin import Twin

    frames = frames_from_runs(Twin(), [0, 1], max_ticks=120)
    return anchor_batch(partition_episodes(frames), anchor_groups(select_anchors(frames)), K)


@pytest.mark.parametrize("threads", [1, 2])
def test_rollout_kernel_equals_the_python_path_bit_for_bit(rep, recorded, threads):
    from cerevla_data.labels.replay import RolloutReplayer, label_anchors

    states, native, nominal, stages = recorded
    assert len(states) > 100
    cfg = LabelConfig(k=K)
    ref = label_anchors(rep, states, native, nominal, stages, cfg)
    got = label_anchors(RolloutReplayer(cfg.task, threads), states, native, nominal, stages, cfg)
    for key in ref:
        assert np.array_equal(ref[key], got[key]), key
    assert set(np.unique(ref["label"])) == {-1, 0, 1}


def test_rollout_kernel_passes_applied_forces_and_steps_on_after_a_warning(rep):
    """Snapshot inputs rollout would zero (applied forces) reach it; a branch that rollout stops at a
    MuJoCo warning (it repeats the state) is replayed by the Python path, which steps on."""
    import mujoco

    from cerevla_data.labels.replay import RolloutReplayer, state_columns

    S = mujoco.mjtState
    cols = {b: state_columns(rep.model, int(b)) for b in (S.mjSTATE_QVEL, S.mjSTATE_QFRC_APPLIED, S.mjSTATE_XFRC_APPLIED)}
    obs = rep.twin.reset(0)
    states = np.repeat(rep.twin.physics.get_state()[None], 4, axis=0)
    states[1, cols[S.mjSTATE_QFRC_APPLIED][0]] = 0.2  # N m on the shoulder
    orange = rep.model.body("orange").id
    states[2, cols[S.mjSTATE_XFRC_APPLIED][6 * orange]] = 2.0  # N on the orange, along x
    states[3, cols[S.mjSTATE_QVEL][0]] = 1e11  # unstable: MuJoCo warns in the first step
    ctrl = rep.to_ctrl(np.repeat(obs.joints[None, None], len(states), axis=0).repeat(K, axis=1))
    ref = rep.relations(states, ctrl)
    assert not np.array_equal(ref[1], ref[0]) and not np.array_equal(ref[2], ref[0])
    assert np.array_equal(RolloutReplayer(rep.twin.task.name, 2).relations(states, ctrl), ref)


def test_state_columns_pick_the_components_mj_getState_returns(rep):
    import mujoco

    from cerevla_data.labels.replay import FULLPHYSICS, state_columns
    from cerevla_data.sim.physics import STATE_SPEC

    m, d = rep.model, rep.data
    rep.twin.reset(3)
    d.qfrc_applied[:] = np.arange(m.nv)
    full = np.empty(mujoco.mj_stateSize(m, STATE_SPEC))
    mujoco.mj_getState(m, d, full, STATE_SPEC)
    for spec in (FULLPHYSICS, int(mujoco.mjtState.mjSTATE_WARMSTART), int(mujoco.mjtState.mjSTATE_USER)):
        part = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, part, spec)
        assert np.array_equal(full[state_columns(m, spec)], part)
