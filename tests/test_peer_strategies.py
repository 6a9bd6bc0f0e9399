"""The comparison rows' planning strategies on hand-made inputs: VLA-Corrector's threshold state
machine and trigger, the delayed schedule, RTC's prefix mask (against LeRobot's own), FutureRTC's
handoff inputs, the mode names with a delay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cerevla_data.errors import InputError
from cerevla_data.runtime.future_rtc import (apply_residual, handoff_inputs, nearest_branch, proxy_state, right_aligned,
                                              state_residual)
from cerevla_data.runtime.modes import MODES, get_mode
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planners import make_planner
from cerevla_data.runtime.planning import FIRST, SCHEDULE, TRIGGER, SchedulePlanner, advance
from cerevla_data.runtime.rtc import RTCConfig, RTCPlanner, blend_prefix, prefix_weights
from cerevla_data.runtime.vla_corrector import (DetectorConfig, ErrorDetector, VLACorrectorConfig,
                                                  VLACorrectorPlanner, consequence_error, consequence_state)


# ------------------------------------------------------------------------- threshold machine
def _warm(det: ErrorDetector, value: float) -> None:
    for _ in range(det.cfg.bootstrap_queue_size):
        assert det.update(value) is False  # never during warm-up
    assert det.ready


def _rising(det: ErrorDetector, low: float, high: float, n: int) -> list[bool]:
    """Feed `high` after a warm-up at `low`: E-bar climbs by alpha-steps (no jump over 0.06)."""
    _warm(det, low)
    return [det.update(high) for _ in range(n)]


def test_fires_on_the_fifth_consecutive_tick_above_not_the_fourth():
    det = ErrorDetector()
    c = det.cfg
    fired = _rising(det, 0.26, 0.30, 10)
    # E-bar_n = 0.30 - 0.04 * 0.65^n; "above" is E-bar > T_on + margin = 0.26 + 0.02 (T_on stays at
    # the warm-up median: the excursion is a minority of the 15-value window)
    ebar = [0.30 - 0.04 * (1 - c.ewma_alpha) ** n for n in range(1, 11)]
    above = [e > 0.26 + c.trigger_margin for e in ebar]
    first_above = above.index(True)
    assert all(above[first_above:first_above + 5])
    assert fired.index(True) == first_above + 4  # the 5th tick above, not the 4th
    assert not any(fired[:first_above + 4])


def test_four_ticks_above_then_one_below_does_not_fire():
    det = ErrorDetector(DetectorConfig(jump_trigger=math.inf))
    _warm(det, 0.0)  # T_on = floor 0.25
    fired = [det.update(0.9) for _ in range(4)] + [det.update(-5.0)] + [det.update(0.9) for _ in range(4)]
    assert det.ebar is not None and not any(fired)


def test_clears_after_five_ticks_below_t_off():
    det = ErrorDetector(DetectorConfig(jump_trigger=math.inf, cooldown_steps=0))
    _warm(det, 0.0)
    fired = [det.update(1.0) for _ in range(5)]
    assert fired == [False] * 4 + [True] and det.alert
    low = []
    for _ in range(5):
        det.update(-10.0)  # E-bar drops below T_off at once and stays there
        low.append(det.alert)
    assert low == [True] * 4 + [False]


def test_jump_fires_at_once_and_cooldown_leaves_only_the_hard_rule():
    det = ErrorDetector()  # cooldown 10, hard rule: 3 ticks above T_on + 0.08
    _warm(det, 0.0)
    assert det.update(2.0) is True  # E-bar 0 -> 0.7: a jump above T_on
    # within the cooldown the normal rules are off; E-bar stays far above T_on + 0.08, so the
    # hard rule fires on its 3rd tick
    assert [det.update(2.0) for _ in range(3)] == [False, False, True]


def test_non_finite_errors_change_nothing():
    det = ErrorDetector()
    _warm(det, 0.1)
    before = (det.ebar, list(det.clean), det.over)
    assert det.update(math.nan) is False and det.update(math.inf) is False
    assert (det.ebar, list(det.clean), det.over) == before


def test_copy_is_independent():
    det = ErrorDetector()
    _warm(det, 0.1)
    twin = det.copy()
    twin.update(5.0)
    assert det.ebar == pytest.approx(0.1) and len(det.clean) == len(twin.clean)
    assert list(det.clean) != list(twin.clean)


def test_consequence_error():
    s = np.ones(7)
    d = np.arange(1.0, 8.0)
    assert consequence_error(d, d, s) == pytest.approx(0.0)
    assert consequence_error(-d, d, s) == pytest.approx(2.0)
    assert consequence_error(d, np.zeros(7), s) == 1.0  # no observed direction
    assert math.isnan(consequence_error(d, np.r_[d[:6], np.nan], s))
    # scaling: a dimension with a large spread counts less
    assert consequence_error(np.r_[1.0, 0, 0, 0, 0, 0, 0], np.r_[1.0, 0, 0, 0, 0, 0, 1.0], np.r_[1, 1, 1, 1, 1, 1, 1e6]) < 1e-6


def test_consequence_state_reads_what_the_robot_has():
    obs = RobotObs(np.arange(6.0), {}, np.array([0.1, 0.2, 0.3]), np.array([1, 2, 3, 4, 5, 6.0]))
    np.testing.assert_array_equal(consequence_state(obs), [0.1, 0.2, 0.3, 5.0, 1, 2, 3])
    blind = consequence_state(RobotObs(np.zeros(6), {}))
    assert np.isnan(blind[:3]).all() and np.isnan(blind[4:]).all() and blind[3] == 0.0


# ------------------------------------------------------------------------------- planners
class Ramp:
    """A nominal whose chunk k is obs.state[0] + 1000 k + row index; records what it saw."""

    name = "ramp"

    def __init__(self):
        self.seen: list[RobotObs] = []

    def reset(self, seed):
        self.seen.clear()

    def chunk(self, obs):
        self.seen.append(obs)
        return obs.state[0] + 1000.0 * len(self.seen) + np.arange(50)[:, None] * np.ones(6)


def _obs(t: int) -> RobotObs:
    """The arm moves +1 mm/tick in x, the gripper stays; state[0] = t tells the ticks apart."""
    return RobotObs(np.r_[float(t), 0, 0, 0, 0, 50.0], {}, np.array([0.001 * t, 0.0, 0.1]),
                    np.array([0.2, 0, 0.03, 0.1, 0.1, 0.05]))


def _drive(planner, ticks: int) -> list:
    planner.reset(0)
    chunk, age, plans = None, 0, []
    for t in range(ticks):
        plan = planner.propose(_obs(t), chunk, age)
        if plan.chunk is not None:
            chunk, age = np.asarray(plan.chunk), 0
        planner.commit(plan, _obs(t))
        planner.executed(chunk[age])
        plans.append((plan, chunk[age].copy()))
        age += 1
    return plans


def test_delayed_schedule_plans_on_the_stale_observation_and_runs_from_index_d():
    nominal = Ramp()
    plans = _drive(SchedulePlanner(nominal, 5, delay=2), 12)
    reasons = [p.reason for p, _ in plans]
    assert reasons == [FIRST, None, None, None, None, SCHEDULE, None, None, None, None, SCHEDULE, None]
    assert [o.state[0] for o in nominal.seen] == [0.0, 3.0, 8.0]  # ticks 5 and 10 saw ticks 3 and 8
    # at tick 5 the chunk planned on tick 3 runs from its row 2
    np.testing.assert_array_equal(plans[5][1], 3.0 + 2000.0 + 2.0)
    np.testing.assert_array_equal(advance(np.arange(5.0)[:, None], 2)[:, 0], [2, 3, 4, 4, 4])


def test_delay_outside_0_to_r_is_refused():
    with pytest.raises(InputError, match="0..R"):
        SchedulePlanner(Ramp(), 5, delay=6)


class FakeDynamics:
    """Predicts the true 10-tick change of `_obs` until its prediction would be due at tick
    `bad_from`, then the opposite one."""

    k, scale = 10, np.ones(7)
    path = "fake"

    def __init__(self, bad_from: int):
        self.bad_from = bad_from
        self.guided: list = []

    def predict(self, z, a, command):
        truth = np.r_[0.001 * self.k, np.zeros(6)]
        made_at = round(z[0] / 0.001)
        return -truth if made_at + self.k >= self.bad_from else truth

    def guide(self, z, a, command, target, step):
        self.guided.append((np.asarray(target), np.asarray(command), step))
        return np.asarray(a) - 7.0


def test_a_trigger_truncates_the_chunk_and_replans_at_that_tick():
    model = FakeDynamics(bad_from=42)
    planner = VLACorrectorPlanner(Ramp(), 5, VLACorrectorConfig(), model)
    plans = _drive(planner, 60)
    triggers = [t for t, (p, _) in enumerate(plans) if p.reason == TRIGGER]
    assert triggers[0] == 42  # E jumps from 0 to 2 on the first bad prediction: the jump rule
    assert 42 % 5 != 0  # not a scheduled replan tick: the chunk was cut short
    assert all(p.reason in (None, FIRST, SCHEDULE) for p, _ in plans[:42])
    # the chunk planned at tick 42 runs from tick 42 on, and the schedule restarts from there
    assert plans[42][1][0] == 42.0 + 1000.0 * len([p for p, _ in plans[:43] if p.chunk is not None])
    replans = [t for t, (p, _) in enumerate(plans) if p.chunk is not None]
    for before, t in zip(replans, replans[1:]):  # the schedule counts from the last replan, trigger or not
        assert plans[t][0].reason == TRIGGER or t - before == 5
    assert len(triggers) > 1  # the hard rule re-fires within the cooldown while E stays at 2
    assert planner.errors[0] == pytest.approx(0.0) and max(planner.errors) == pytest.approx(2.0)
    assert model.guided == []  # truncate-and-replan only


def test_the_guided_variant_steps_the_first_action_of_the_replan():
    model = FakeDynamics(bad_from=42)
    plans = _drive(VLACorrectorPlanner(Ramp(), 5, VLACorrectorConfig(), model, guided=True), 44)
    chunk_42 = plans[42][0].chunk
    assert plans[42][0].reason == TRIGGER and len(model.guided) == 1
    # row 0 moved by guide's -7, the later rows with it, fading linearly (the nominal's rows step by 1)
    n = len(chunk_42)
    np.testing.assert_allclose(chunk_42 - chunk_42[0], (np.arange(n) * (1.0 + 7.0 / n))[:, None] * np.ones(6))
    # the target is the predicted change minus the observed one, (-truth) - truth; the command in
    # force is the action executed at tick 41; the step is what the original's steps sum to at eta = 1
    target, command, step = model.guided[0]
    np.testing.assert_allclose(target, np.r_[-0.02, np.zeros(6)])
    np.testing.assert_array_equal(command, plans[41][1])
    assert step == pytest.approx(0.55)


def test_propose_changes_no_state():
    planner = VLACorrectorPlanner(Ramp(), 5, VLACorrectorConfig(), FakeDynamics(bad_from=30))
    _drive(planner, 35)
    snapshot = (planner.t, len(planner.pending), planner.detector.ebar, list(planner.detector.clean))
    for _ in range(3):
        planner.propose(_obs(35), np.zeros((50, 6)), 1)
    assert snapshot == (planner.t, len(planner.pending), planner.detector.ebar, list(planner.detector.clean))


# ------------------------------------------------------------------------------------ RTC
@pytest.mark.parametrize("delay, horizon, total", [(0, 10, 50), (2, 10, 50), (4, 10, 50), (3, 5, 20), (7, 5, 20),
                                                   (2, 10, 8)])
def test_prefix_weights_are_lerobots(delay, horizon, total):
    from lerobot.configs import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig as LeRobotRTCConfig
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    ref = RTCProcessor(LeRobotRTCConfig(prefix_attention_schedule=RTCAttentionSchedule.LINEAR, execution_horizon=horizon))
    np.testing.assert_allclose(prefix_weights(delay, horizon, total),
                               ref.get_prefix_weights(delay, horizon, total).numpy(), atol=1e-7)


def test_blend_keeps_the_committed_prefix_and_fades_to_the_new_chunk():
    new, old = np.zeros((50, 6)), np.ones((45, 6))
    out = blend_prefix(new, old, delay=2, horizon=10)
    np.testing.assert_array_equal(out[:2], 1.0)
    assert np.all(np.diff(out[:, 0]) <= 0) and np.all(out[10:] == 0.0) and 0 < out[2, 0] < 1


def test_rtc_plans_on_the_stale_observation_blends_and_runs_from_index_d():
    nominal = Ramp()
    planner = RTCPlanner(nominal, 5, 2, RTCConfig())
    plans = _drive(planner, 6)
    first = plans[0][0].chunk
    new = 3.0 + 2000.0 + np.arange(50)[:, None] * np.ones(6)  # the query at tick 5 saw tick 3
    expected = advance(blend_prefix(new, first[3:], 2, 10), 2)
    np.testing.assert_allclose(plans[5][0].chunk, expected)
    assert [o.state[0] for o in nominal.seen] == [0.0, 3.0] and planner.describe()["inpainting"].startswith("prefix blending")


class Step:
    """A nominal whose plan switches from 0 to 1 once it sees tick 20 or later."""

    name = "step"

    def reset(self, seed):
        pass

    def chunk(self, obs):
        return np.full((50, 6), float(obs.state[0] >= 20))


@pytest.mark.parametrize("mode, reaches", [("base@2", 25), ("rtc_handoff@2", 28), ("rtc@2", 32)])
def test_a_plan_change_reaches_the_command_after_the_ramp(mode, reaches):
    """At R = 5, d = 2, the first query to see the change runs at tick 25. With H = R the ramp ends
    at the handoff: 90 % after 3 more ticks. With LeRobot's default H = 10 > R every executed row
    lies on the ramp, a low-pass filter: 7 ticks."""
    plans = _drive(make_planner(get_mode(mode), Step(), 5), 60)
    assert next(t for t, (_, a) in enumerate(plans) if a[0] >= 0.9) == reaches


# ------------------------------------------------------------------------------ FutureRTC
def test_handoff_inputs_proxy_and_mask():
    state = np.array([[1.0, 2, 3, 4, 5, 6]])
    committed = right_aligned(np.array([[10.0] * 6, [20.0] * 6]), 5, 6)[None]
    robot, objects, proxy = handoff_inputs(state, committed, np.array([2]), 5, np.zeros((1, 3)), np.ones((1, 3)),
                                           np.array([True]))
    np.testing.assert_array_equal(proxy[0], 20.0)  # the last committed goal
    mask = robot[0, 6 + 30: 6 + 30 + 5]
    np.testing.assert_array_equal(mask, [0, 0, 0, 1, 1])
    rel = robot[0, 6:36].reshape(5, 6)
    np.testing.assert_array_equal(rel[:3], 0.0)
    np.testing.assert_array_equal(rel[3:], [[9, 8, 7, 6, 5, 4], [19, 18, 17, 16, 15, 14]])
    assert objects.shape == (1, robot.shape[1] + 4) and objects[0, -1] == 1.0
    _, _, at_zero = handoff_inputs(state, np.zeros((1, 5, 6)), np.array([0]), 5)
    np.testing.assert_array_equal(at_zero, state)


def test_osc_proxy_integrates_the_committed_deltas():
    """LIBERO's OSC deltas: the EEF position moves POS_RATE per unit per tick, the rotation is
    composed in the world frame (R(delta) @ R, as the controller sets its goal), zero rows of the
    buffer (not committed) move nothing, the fingers are held; d = 0 is the stale state."""
    from scipy.spatial.transform import Rotation

    from cerevla_data.sim.libero.physics import POS_RATE, ROT_RATE

    state = np.array([[0.1, -0.2, 0.9, np.pi - 0.05, 0.1, 0.0, 0.03, -0.03]])
    moves = np.array([[1.0, 0, -0.5, 0, 0, 0.4, 1], [0.5, 0.2, 0, 0.2, 0, 0, -1]])
    committed = right_aligned(moves, 5, 7)[None]
    proxy = proxy_state(state, committed, np.array([2]), delta_actions=True)
    np.testing.assert_allclose(proxy[0, :3], state[0, :3] + POS_RATE * moves[:, :3].sum(0))
    expected = (Rotation.from_rotvec(ROT_RATE * moves[1, 3:6]) * Rotation.from_rotvec(ROT_RATE * moves[0, 3:6])
                * Rotation.from_rotvec(state[0, 3:6]))
    assert (Rotation.from_rotvec(proxy[0, 3:6]) * expected.inv()).magnitude() < 1e-12
    assert np.linalg.norm(proxy[0, 3:6] - state[0, 3:6]) < 0.2  # on the stale branch, not flipped to -pi
    np.testing.assert_array_equal(proxy[0, 6:], state[0, 6:])
    np.testing.assert_array_equal(proxy_state(state, np.zeros((1, 5, 7)), np.array([0]), True), state)


def test_axis_angle_branch_and_residual_round_trip():
    near_pi = np.array([[np.pi - 0.01, 0.0, 0.0]])
    flipped = -near_pi * (np.pi + 0.01) / (np.pi - 0.01)  # the same rotation, the other side of pi
    np.testing.assert_allclose(nearest_branch(near_pi, flipped), flipped)
    np.testing.assert_allclose(nearest_branch(near_pi, near_pi), near_pi)
    rng = np.random.default_rng(0)
    proxy = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 3)), rng.uniform(0, 0.04, (20, 2))], axis=1)
    truth = proxy + np.concatenate([rng.normal(0, 0.01, (20, 3)), rng.normal(0, 0.05, (20, 3)),
                                    rng.normal(0, 0.001, (20, 2))], axis=1)
    for delta in (True, False):
        back = apply_residual(proxy, state_residual(truth, proxy, delta), delta)
        np.testing.assert_allclose(back, truth, atol=1e-9)


# ------------------------------------------------------------------------------------ modes
def test_mode_names_with_a_delay():
    m = get_mode("future_rtc@4")
    assert m.delay == 4 and m.title == "FutureRTC (d = 4)" and m.planning == "future_rtc"
    assert get_mode("base@2").title == "Base (d = 2, uncompensated)"
    assert get_mode(m) is m
    for bad in ("frr@2", "cerevla@1", "future_rtc@x", "future_rtc@-1", "nope@2"):
        with pytest.raises(InputError):
            get_mode(bad)


def test_ablations_are_governed_modes_with_gates():
    assert MODES["h1_only"].gates == ("h1", "cf") and MODES["h5_only"].gates == ("h5",)
    assert MODES["h1_h5"].gates == ("h1", "h5") and MODES["cerevla"].gates == ("h1", "h5", "cf")
    assert all(MODES[m].governed and MODES[m].residual for m in ("h1_only", "h5_only", "h1_h5"))
