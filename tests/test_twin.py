"""The SO-101 twin: exact restore, stage logic, utility, success, determinism."""

from __future__ import annotations

import subprocess
import sys

import mujoco
import numpy as np
import pytest

from cerevla_data.rollout.runner import Runner
from cerevla_data.sim.physics import Snapshot
from cerevla_data.sim.tasks.base import APPROACH, PLACE, utility
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import JointUnits


@pytest.fixture(scope="module")
def twin() -> Twin:
    return Twin()


@pytest.fixture(scope="module")
def episode(twin):
    return Runner(twin, "noisy_expert").run(3, "frr", record=True).log.arrays()


def _place_orange(twin: Twin, xyz, vel=(0, 0, 0)) -> None:
    task, d = twin.task, twin.physics.data
    adr, dof = task._orange_qpos, task._orange_dof
    d.qpos[adr : adr + 7] = [*xyz, 1, 0, 0, 0]
    d.qvel[dof : dof + 6] = [*vel, 0, 0, 0]
    mujoco.mj_forward(twin.model, d)


def _steps(twin: Twin, actions) -> np.ndarray:
    for a in actions:
        twin.step(a)
    return twin.physics.get_state()


def test_restore_is_bit_exact_after_another_branch(twin, episode):
    states, actions = episode["sim_state"], episode["action"]
    t = len(actions) // 2
    snap = Snapshot(states[t], t)
    twin.restore(snap)
    _steps(twin, actions[t : t + 10] + 7.0)  # a different branch from the same state
    twin.restore(snap)
    assert np.array_equal(_steps(twin, actions[t : t + 5]), states[t + 5])
    assert twin.tick == t + 5


def test_replay_from_start_matches_recording(twin, episode):
    states, actions = episode["sim_state"], episode["action"]
    twin.reset(3)
    assert np.array_equal(twin.physics.get_state(), states[0])
    assert np.array_equal(_steps(twin, actions[:40]), states[40])


def test_restore_is_exact_in_a_fresh_process(twin, episode, tmp_path):
    states, actions = episode["sim_state"], episode["action"]
    t = 20
    np.savez(tmp_path / "x.npz", state=states[t], actions=actions[t : t + 5])
    code = (
        "import numpy as np, sys; from cerevla_data.sim.twin import Twin; from cerevla_data.sim.physics import Snapshot;"
        f"z = np.load({str(tmp_path / 'x.npz')!r}); tw = Twin(); tw.restore(Snapshot(z['state'], {t}));"
        "[tw.step(a) for a in z['actions']]; np.save(sys.argv[1], tw.physics.get_state())"
    )
    out = tmp_path / "out.npy"
    subprocess.run([sys.executable, "-c", code, str(out)], check=True)
    assert np.array_equal(np.load(out), states[t + 5])


def test_whole_episodes_are_deterministic(twin):
    runner = Runner(twin, "noisy_expert")
    a = runner.run(5, "frr", record=True).log.arrays()
    runner.run(6, "base")  # something else in between must not matter
    b = runner.run(5, "frr", record=True).log.arrays()
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    c = runner.run(7, "frr", record=True).log.arrays()
    assert not np.array_equal(a["sim_state"][0], c["sim_state"][0])


def test_units_round_trip_and_ranges(twin):
    units = JointUnits.from_model(twin.model)
    x = np.array([-100, -50, 0, 50, 100, 0.0])
    assert np.allclose(units.from_radians(units.to_radians(x)), x)
    assert np.allclose(units.to_radians([-100] * 5 + [0]), units.low_rad)
    assert np.allclose(units.to_radians([100] * 6), units.high_rad)


def test_stage_and_utility_on_hand_built_states(twin):
    twin.reset(0)
    task, p = twin.task, twin.physics
    _place_orange(twin, (0.25, -0.05, 0.025))
    assert task.stage(p) == APPROACH and not task.is_grasped(p)
    obj, eef, goal = (np.array(v) for v in task.positions(p))
    r = task.relation(p)
    assert np.allclose(r[:3], obj - eef) and np.allclose(r[3:6], obj - goal) and r[6] == 0
    assert task.utility(p) == pytest.approx(-np.linalg.norm(obj - eef))
    assert task.utility(p, PLACE) == pytest.approx(-np.linalg.norm(obj - goal))
    # In the basket the stage is place, whatever the gripper does.
    _place_orange(twin, (*task.scene.basket_center, 0.03))
    assert task.stage(p) == PLACE


def test_utility_is_stage_dependent_and_vectorized():
    r = np.array([[3.0, 4.0, 0, 0, 0, 1.0, 0.5], [0, 0, 0, 6.0, 8.0, 0, -2.0]])
    assert np.allclose(utility(r, APPROACH), [-5.0, 0.0])
    assert np.allclose(utility(r, PLACE), [-1.0, -10.0])
    assert np.allclose(utility(r, 2), [-0.5, -2.0])


def test_success_needs_orange_at_rest_inside_and_released(twin):
    twin.reset(0)
    cx, cy = twin.task.scene.basket_center
    _place_orange(twin, (cx, cy, 0.0301))
    assert twin.is_success()
    _place_orange(twin, (cx, cy, 0.0301), vel=(0.2, 0, 0))
    assert not twin.is_success()  # still moving
    _place_orange(twin, (cx + 0.1, cy, 0.025))
    assert not twin.is_success()  # outside the basket


def test_bad_action_is_refused(twin):
    twin.reset(0)
    with pytest.raises(ValueError):
        twin.step(np.array([0, 0, np.nan, 0, 0, 0]))


def test_gym_env_by_id():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import cerevla_data.sim.gym_env  # noqa: F401  (registers the id)

    env = gym.make("cerevla/SO101OrangeBasket-v0")
    obs, info = env.reset(seed=1)
    assert obs["agent_pos"].shape == (6,) and obs["environment_state"].shape == (9,)
    obs2, reward, terminated, truncated, info = env.step(obs["agent_pos"])
    assert reward == 0.0 and not terminated and "is_success" in info
    check_env(env.unwrapped, skip_render_check=True)
