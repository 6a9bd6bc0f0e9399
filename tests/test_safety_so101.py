"""The safety layer on LeRobot's own `SO101Follower`, driven through a fake Feetech bus.

Every goal position the bus receives must lie inside the joint limits and within max_step of
the present position it was applied to, under wild and non-finite model outputs, a lost bus,
a stalled policy and Ctrl-C; every stop holds the arm, disconnects (torque off) and closes the log.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from fake_feetech_bus import FakeFeetechBus
from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig

from cerevla_data.errors import InputError
from cerevla_data.perception.orange import OrangeEstimator
from cerevla_data.perception.twin import twin_perception_config
from cerevla_data.runtime.modes import MODES
from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.runtime.tick import TickStep
from cerevla_data.sim.render import TwinCameras
from cerevla_data.sim.twin import Twin
from cerevla_deploy.control.configuration_deploy import DeployConfig, SafetyConfig, SO101RobotConfig
from cerevla_deploy.control.loop import ControlLoop
from cerevla_deploy.control.robots import MOTORS, LeRobotFollower
from cerevla_deploy.control.runlog import RunLog, read_ticks
from cerevla_models.consequence.evaluator import GovernedEvaluator

MAX_STEP, GRIPPER_STEP = 4.0, 8.0


# ------------------------------------------------------------------------------ fakes
class WildNominal:
    """Chunks far outside the limits; NaN chunks, a stall or an error on chosen calls (1-based)."""

    name = "wild"

    def __init__(self, nan_calls=(), stall_call=None, stall_s=0.0, fail_call=None):
        self.nan_calls, self.stall_call, self.stall_s, self.fail_call = set(nan_calls), stall_call, stall_s, fail_call
        self.release = threading.Event()  # ends a stall early
        self.stall_over = False

    def reset(self, seed):
        self.rng = np.random.default_rng(seed)
        self.calls = 0

    def chunk(self, obs):
        self.calls += 1
        if self.calls == self.stall_call:
            self.release.wait(self.stall_s)
            self.stall_over = True
        if self.calls == self.fail_call:
            raise RuntimeError("CUDA error: device-side assert triggered")
        c = self.rng.uniform(-250.0, 250.0, (50, 6))
        if self.calls in self.nan_calls:
            c[:, 2] = np.nan
        return c


class WildResidual:
    """Huge corrections; NaN / inf / malformed on a schedule (per tick)."""

    name = "wild"

    def reset(self, seed):
        self.rng = np.random.default_rng(seed + 1)
        self.tick = 0

    def propose(self, obs, chunk, age):
        self.tick += 1
        delta = self.rng.normal(0.0, 80.0, 6)
        if self.tick % 7 == 0:
            delta[1] = np.nan
        if self.tick % 11 == 0:
            delta[4] = np.inf
        if self.tick % 13 == 0:
            return np.ones(3), 0.5  # wrong shape
        alpha = np.nan if self.tick % 17 == 0 else 0.8
        return delta, alpha


# ---------------------------------------------------------------------------- fixtures
def make_follower(tmp_path: Path, fk: bool = False, start: dict | None = None,
                  **bus_kwargs) -> tuple[LeRobotFollower, FakeFeetechBus]:
    cfg = SO101FollowerConfig(port="/dev/fake-so101", id="test_arm", calibration_dir=tmp_path / "calib", use_degrees=False)
    robot = SO101Follower(cfg)
    bus = FakeFeetechBus(robot.bus.motors, start=start or {"shoulder_lift": -95.0, "gripper": 3.0}, **bus_kwargs)
    robot.bus = bus
    return LeRobotFollower(robot, forward_kinematics=fk), bus


def make_safety() -> SafetyLayer:
    return SafetyLayer.from_config(SafetyConfig(max_step=MAX_STEP, gripper_max_step=GRIPPER_STEP))


def run_loop(tmp_path, robot, nominal, residual=None, mode="frr", max_ticks=60, evaluator=None, **deadlines):
    log = RunLog(tmp_path / "run.mcap", queue_size=1024)
    deadlines = {"policy_deadline_s": 0.25, "warmup_deadline_s": 0.25, **deadlines}
    safety = SafetyConfig(max_step=MAX_STEP, gripper_max_step=GRIPPER_STEP, **deadlines)
    cfg = DeployConfig(robot=SO101RobotConfig(), mode=mode, max_ticks=max_ticks, realtime=False, safety=safety)
    step = TickStep(MODES[mode], nominal, residual, evaluator, make_safety())
    loop = ControlLoop(robot, step, log, cfg, summary_path=tmp_path / "run.summary.json")
    return loop.run()


def assert_goals_safe(bus: FakeFeetechBus, safety: SafetyLayer) -> np.ndarray:
    assert bus.goals, "no goal reached the bus"
    goals = np.array([[w.goal[m] for m in MOTORS] for w in bus.goals])
    present = np.array([[w.present[m] for m in MOTORS] for w in bus.goals])
    assert np.all(np.isfinite(goals))
    assert np.all(goals >= safety.low) and np.all(goals <= safety.high)
    assert np.all(np.abs(goals - present) <= safety.max_step + 1e-9)
    return goals


def assert_closed(tmp_path: Path, summary: dict, ticks: int) -> dict:
    assert summary["log"]["closed"] and summary["log"]["error"] is None
    assert (tmp_path / "run.mcap").is_file() and not (tmp_path / "run.mcap.part").exists()
    assert len(read_ticks(tmp_path / "run.mcap")) == ticks == summary["ticks"]
    on_disk = json.loads((tmp_path / "run.summary.json").read_text())
    assert on_disk["stop_reason"] == summary["stop_reason"] and on_disk["ticks"] == ticks
    return on_disk


def assert_stopped_safely(bus: FakeFeetechBus) -> None:
    assert bus.calls[-1] == "disconnect(disable_torque=True)"
    assert not bus.connected and not any(bus.torque.values())


# ------------------------------------------------------------------------------- tests
def test_follower_wrapper_speaks_lerobot(tmp_path):
    robot, bus = make_follower(tmp_path)
    robot.connect()
    assert bus.calls == ["connect", "configure_motors"] and all(bus.torque.values())
    assert ("Operating_Mode", "gripper", 0) in bus.register_writes  # LeRobot's configure() ran
    obs = robot.get_observation()
    np.testing.assert_array_equal(obs.state, [0, -95, 0, 0, 0, 3])
    assert obs.eef_pos is None and obs.env_state is None and obs.stage is None
    sent = robot.send_action(obs.state + 1.0)
    np.testing.assert_array_equal(sent, obs.state + 1.0)
    assert bus.goals[-1].goal["gripper"] == 4.0
    robot.disconnect()
    assert_stopped_safely(bus)


def test_safety_layer_rules():
    s = make_safety()
    present = np.array([0.0, -98.0, 50.0, 99.0, 0.0, 2.0])
    out = s.filter(np.array([50.0, -150.0, 50.0, 150.0, np.inf, -20.0]), present, present)
    assert out.source == "nonfinite_governed"  # executed the nominal (= present here)
    res = s.filter(np.array([50.0, -150.0, 50.0, 150.0, -3.0, -20.0]), present, present)
    np.testing.assert_allclose(res.action, [4.0, -100.0, 50.0, 100.0, -3.0, 0.0])
    assert res.limit_clipped and res.step_clipped
    both_bad = s.filter(np.full(6, np.nan), np.full(6, np.nan), present)
    assert both_bad.source == "nonfinite_nominal"
    np.testing.assert_array_equal(both_bad.action, present)  # hold
    outside = np.array([120.0, 0, 0, 0, 0, 50])  # present outside the limits: move toward them, no jump
    np.testing.assert_allclose(s.filter(np.zeros(6), outside, outside).action[0], 116.0)
    with pytest.raises(InputError):
        SafetyLayer.from_config(SafetyConfig(low=[-120.0] * 5 + [0.0]))
    tight = SafetyLayer.from_config(SafetyConfig(low=[-50.0] * 5 + [10.0], high=[50.0] * 5 + [90.0]))
    np.testing.assert_array_equal(tight.filter(np.full(6, 99.0), np.zeros(6), np.full(6, 48.0)).action, [50.0] * 5 + [90.0])


@pytest.mark.parametrize("mode", ["base", "frr"])
def test_every_goal_within_limits_and_step_under_nan_outputs(tmp_path, mode):
    robot, bus = make_follower(tmp_path)
    nominal = WildNominal(nan_calls={3, 7})
    summary = run_loop(tmp_path, robot, nominal, None if mode == "base" else WildResidual(), mode=mode, max_ticks=60)
    assert summary["stop_reason"] == "max_ticks" and summary["exit_code"] == 0 and not summary["fault"]
    assert_goals_safe(bus, make_safety())
    assert summary["nonfinite"]["nominal"] == 10  # two NaN chunks x R=5 ticks: held the present position
    if mode == "frr":
        assert summary["nonfinite"]["native"] > 5  # NaN / inf / malformed residuals executed a_N
    assert summary["safety"]["step_clipped"] > 40 and summary["safety"]["limit_clipped"] > 5
    assert summary["shutdown"]["held"] and summary["shutdown"]["disconnected"]
    assert_stopped_safely(bus)
    assert len(bus.goals) == 61  # 60 ticks + the hold at the stop (the warm-up sends nothing)
    ticks = read_ticks(tmp_path / "run.mcap")
    assert_closed(tmp_path, summary, 60)
    held = [t for t in ticks if t["a_N"] == t["observation"]["state"]]
    assert len(held) >= 10  # the NaN-chunk ticks
    for t in ticks[10:15]:  # held: the present position, at the float32 precision every command is recorded in
        np.testing.assert_array_equal(t["a_exec"], np.float32(t["observation"]["state"]).astype(np.float64))


def test_bus_lost_stops_safely(tmp_path):
    robot, bus = make_follower(tmp_path, fail_read_after=25)  # read 1 is the warm-up observation
    summary = run_loop(tmp_path, robot, WildNominal(), WildResidual(), mode="frr", max_ticks=100)
    assert summary["stop_reason"] == "bus_lost" and summary["fault"] and summary["exit_code"] == 1
    assert "ConnectionError" in summary["stop_detail"] and summary["ticks"] == 24
    assert_goals_safe(bus, make_safety())
    assert "hold_read_error" in summary["shutdown"] and summary["shutdown"]["disconnected"]
    assert_stopped_safely(bus)
    assert_closed(tmp_path, summary, 24)


def test_bus_lost_on_write_stops_safely(tmp_path):
    robot, bus = make_follower(tmp_path, fail_write_after=12)
    summary = run_loop(tmp_path, robot, WildNominal(), WildResidual(), mode="frr", max_ticks=100)
    assert summary["stop_reason"] == "bus_lost" and summary["ticks"] == 12 and summary["exit_code"] == 1
    assert summary["shutdown"]["held"] is False and summary["shutdown"]["disconnected"]
    assert_goals_safe(bus, make_safety())
    assert_closed(tmp_path, summary, 12)


def test_stalled_policy_stops_safely(tmp_path):
    robot, bus = make_follower(tmp_path)
    nominal = WildNominal(stall_call=4, stall_s=60.0)  # 4th chunk (tick 15) blocks far past the 0.25 s deadline
    summary = run_loop(tmp_path, robot, nominal, WildResidual(), mode="frr", max_ticks=100)
    assert not nominal.stall_over  # the loop stopped without waiting for the stalled call
    nominal.release.set()
    assert summary["stop_reason"] == "policy_stall" and summary["exit_code"] == 1 and summary["ticks"] == 15
    goals = assert_goals_safe(bus, make_safety())
    last = bus.goals[-1]  # the hold: the present position itself
    np.testing.assert_allclose(goals[-1], [last.present[m] for m in MOTORS])
    assert_stopped_safely(bus)
    assert_closed(tmp_path, summary, 15)


def test_policy_error_stops_safely(tmp_path):
    robot, bus = make_follower(tmp_path)
    summary = run_loop(tmp_path, robot, WildNominal(fail_call=3), WildResidual(), mode="frr", max_ticks=100)
    assert summary["stop_reason"] == "policy_error" and "CUDA error" in summary["stop_detail"]
    assert summary["ticks"] == 10 and summary["exit_code"] == 1  # the third chunk after the warm-up
    assert_goals_safe(bus, make_safety())
    assert_stopped_safely(bus)
    assert_closed(tmp_path, summary, 10)


def test_stall_during_warmup_never_moves_the_arm(tmp_path):
    robot, bus = make_follower(tmp_path)
    summary = run_loop(tmp_path, robot, WildNominal(stall_call=1, stall_s=1.0), WildResidual(), mode="frr")
    assert summary["stop_reason"] == "policy_stall" and summary["ticks"] == 0 and "warm-up" in summary["stop_detail"]
    assert len(bus.goals) == 1 and bus.goals[0].goal == bus.goals[0].present  # only the hold
    assert_stopped_safely(bus)
    assert_closed(tmp_path, summary, 0)


def test_ctrl_c_stops_safely_and_closes_log(tmp_path):
    robot, bus = make_follower(tmp_path, interrupt_on_read=31)  # Ctrl-C in tick 29's read (read 1: warm-up)
    summary = run_loop(tmp_path, robot, WildNominal(), WildResidual(), mode="frr", max_ticks=100)
    assert summary["stop_reason"] == "interrupted" and summary["exit_code"] == 130 and summary["ticks"] == 29
    assert summary["shutdown"]["held"]
    assert_goals_safe(bus, make_safety())
    assert_stopped_safely(bus)
    on_disk = assert_closed(tmp_path, summary, 29)
    assert on_disk["exit_code"] == 130


def test_governed_on_real_arm_without_perception_executes_nominal(tmp_path, h5_artifact):
    """No eef/object evidence on a bare arm: every corrected tick is vetoed, the arm runs a_N."""

    class GentleNominal:
        name = "gentle"

        def reset(self, seed):
            self.k = 0

        def chunk(self, obs):
            self.k += 1
            return obs.state + np.linspace(0.0, 2.0, 50)[:, None] * np.array([1, 1, -1, 1, 0, 1])

    class SmallResidual:
        name = "small"

        def reset(self, seed):
            pass

        def propose(self, obs, chunk, age):
            return np.full(6, 1.5), 0.7

    robot, bus = make_follower(tmp_path)
    ev = GovernedEvaluator.load(h5_artifact)
    summary = run_loop(tmp_path, robot, GentleNominal(), SmallResidual(), mode="cerevla", max_ticks=20, evaluator=ev)
    assert summary["stop_reason"] == "max_ticks" and summary["vetoes"] == 20
    ticks = read_ticks(tmp_path / "run.mcap")
    assert all(t["veto"] and t["reason"] == "veto_nonfinite_evidence" and t["qK"] is None for t in ticks)
    for t in ticks:
        np.testing.assert_allclose(t["a_G"], t["a_N"], atol=1e-4)  # float32-rounded a_N
    assert_goals_safe(bus, make_safety())


@pytest.fixture(scope="module")
def h5_artifact(tmp_path_factory) -> Path:
    """A synthetic H5 artifact (the real-data one is built in test_deploy_loop)."""
    from synthetic_labels import synthetic_labels

    from cerevla_data.tables import FEATURE_NAMES
    from cerevla_models.h5.classifier import H5Classifier, h5_sample_weights
    from cerevla_models.h5.artifact import save_h5

    table = synthetic_labels(seed=3)
    y = table.get_column("label").to_numpy()
    model = H5Classifier(alpha=1.0).fit(table.select(FEATURE_NAMES).to_numpy(), y, h5_sample_weights(table))
    return save_h5(model, tmp_path_factory.mktemp("h5") / "h5.json")


def test_frr_residual_on_the_arm_with_forward_kinematics(tmp_path):
    """FRR reads joints + grasp point: on the bare arm the grasp point comes from the twin's MJCF."""
    import torch
    from cerevla_models.frr import FRRConfig, FRRModel
    from cerevla_models.frr.source import FRRSource

    torch.manual_seed(1)
    ckpt = tmp_path / "frr"
    FRRModel(FRRConfig(hidden_dim=32, flow_width=32, flow_blocks=1, time_embed_dim=16, n_candidates=2,
                       heun_steps=1)).save_pretrained(ckpt)
    robot, bus = make_follower(tmp_path, fk=True)
    summary = run_loop(tmp_path, robot, WildNominal(), FRRSource.load(ckpt), mode="frr", max_ticks=15,
                       policy_deadline_s=10.0, warmup_deadline_s=30.0)  # torch on a loaded CI box
    assert summary["stop_reason"] == "max_ticks" and summary["nonfinite"]["native"] == 0
    ticks = read_ticks(tmp_path / "run.mcap")
    assert all(len(t["observation"]["eef_pos"]) == 3 and t["observation"]["env_state"] is None for t in ticks)
    assert_goals_safe(bus, make_safety())


class HoldNominal:
    """A nominal that holds the present position."""

    name = "hold"

    def reset(self, seed):
        pass

    def chunk(self, obs):
        return np.tile(obs.state, (50, 1))


def perceiving_arm(tmp_path: Path, start: dict | None = None, wrist_shift=None):
    """LeRobot's follower with front and wrist cameras (320x240) that show the twin posed by the
    bus's own joint readings, and the twin's estimator; `wrist_shift`: the wrist camera bumped
    (m, along its own axes) after calibration."""
    import mujoco
    from twin_cameras import FakeTwinCamera

    twin = Twin()
    twin.reset(0)
    if start == "twin":
        start = dict(zip(MOTORS, twin.units.from_radians(twin.task.start_q)))
    robot, bus = make_follower(tmp_path, start=start)

    def posed():  # the twin's arm where the bus says the arm is; the orange where the twin put it
        q = twin.units.to_radians(np.array([bus.present[m] for m in MOTORS]))
        twin.physics.data.qpos[twin.physics.qpos_ids] = q
        mujoco.mj_kinematics(twin.model, twin.physics.data)
        return twin.physics.data

    robot.robot.cameras = {"front": FakeTwinCamera("front", posed, 320, 240),
                           "wrist": FakeTwinCamera("wrist", posed, 320, 240, shift=wrist_shift)}
    with TwinCameras(width=320, height=240) as cams:
        estimator = OrangeEstimator(twin_perception_config(cams))
    return LeRobotFollower(robot.robot, forward_kinematics=True, estimator=estimator), bus


def test_governed_on_real_arm_with_camera_perception_decides_on_evidence(tmp_path, h5_artifact, gl):
    """LeRobot's follower with two cameras that show the twin posed by the bus's own joint readings:
    the estimator finds the orange, H1/H5 have evidence, and the governor vetoes some corrections
    and keeps others (without perception it vetoed them all, above)."""
    from cerevla_models.consequence.governor import GovernorConfig

    class Alternating:
        """A shoulder_pan correction that swings the jaws left, then right: toward the orange on
        some ticks and away from it on others."""

        name = "alternating"

        def reset(self, seed):
            self.k = 0

        def propose(self, obs, chunk, age):
            self.k += 1
            return np.array([4.0 if self.k % 2 else -4.0, 0, 0, 0, 0, 0]), 1.0

    arm, bus = perceiving_arm(tmp_path)
    ev = GovernedEvaluator.load(h5_artifact, config=GovernorConfig(tau1=0.0, tauK=1e9, delta=0.0))
    summary = run_loop(tmp_path, arm, HoldNominal(), Alternating(), mode="cerevla", max_ticks=12, evaluator=ev,
                       policy_deadline_s=10.0, warmup_deadline_s=30.0)
    assert summary["stop_reason"] == "max_ticks" and summary["evaluator_errors"] == 0
    assert summary["perception_notice"] is None  # the cameras agree with their calibration
    ticks = read_ticks(tmp_path / "run.mcap")
    assert all(t["q1"] is not None and t["observation"]["env_state"][0] is not None for t in ticks)  # seen
    vetoed = [t["veto"] for t in ticks]
    assert 0 < sum(vetoed) < len(vetoed)
    for t in ticks:
        np.testing.assert_allclose(t["a_G"], t["a_N"] if t["veto"] else t["a_S"], atol=1e-4)
        assert t["veto"] == (t["q1"] < 0)  # the H1 gate decides here (tauK is open, delta 0)
    assert_goals_safe(bus, make_safety())


def test_a_bumped_camera_is_noticed_and_the_run_falls_back_to_the_nominal(tmp_path, h5_artifact, gl, capsys):
    """The wrist camera moved 1 cm after calibration: within a few ticks the calibration monitor
    says so (one line, the summary, the log), and from then on the orange is unknown, so the
    governor vetoes every correction (fail-closed)."""
    from cerevla_models.consequence.governor import GovernorConfig

    class Nudge:
        name = "nudge"

        def reset(self, seed):
            pass

        def propose(self, obs, chunk, age):
            return np.array([1.0, 0, 0, 0, 0, 0]), 1.0

    arm, bus = perceiving_arm(tmp_path, start="twin", wrist_shift=(0.01, 0.0, 0.0))
    ev = GovernedEvaluator.load(h5_artifact, config=GovernorConfig(tau1=-1e9, tauK=1e9, delta=0.0))
    summary = run_loop(tmp_path, arm, HoldNominal(), Nudge(), mode="cerevla", max_ticks=16, evaluator=ev,
                       policy_deadline_s=10.0, warmup_deadline_s=30.0)
    notice = summary["perception_notice"]
    assert summary["stop_reason"] == "max_ticks" and notice is not None and notice["tick"] < 12
    assert "a camera moved since calibration" in notice["text"]
    err = capsys.readouterr().err
    assert err.count("a camera moved since calibration") == 1 and "fail-closed" in err
    ticks = read_ticks(tmp_path / "run.mcap")
    before, after = ticks[: notice["tick"]], ticks[notice["tick"]:]
    assert all(t["observation"]["env_state"][0] is not None and t["notice"] is None for t in before)
    assert after and all(t["observation"]["env_state"][0] is None and t["veto"] and t["notice"] for t in after)
    assert not any(t["veto"] for t in before)  # the gates were open while the orange was known
    assert_goals_safe(bus, make_safety())
