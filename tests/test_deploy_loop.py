"""`cerevla-deploy run` on the twin end to end, the loop's pacing, the MCAP run log, config errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mcap.reader import make_reader

from cerevla_data.runtime.modes import MODES
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.runtime.tick import TickStep
from cerevla_deploy.control.cli import main
from cerevla_deploy.control.configuration_deploy import DeployConfig
from cerevla_deploy.control.loop import ControlLoop
from cerevla_deploy.control.robots import SimRobot
from cerevla_deploy.control.runlog import TICK_TOPIC, RunLog, read_ticks

TICK_FIELDS = {"frame_index", "t", "observation", "replanned", "plan_age", "alpha", "a_N", "a_S", "a_G", "a_exec",
               "veto", "q1", "qK", "cf_norm", "reason", "safety", "timings"}


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def h5_path(tmp_path_factory) -> Path:
    """A real H5 artifact: twin frr episodes -> parquet -> `cerevla-data label` -> `cerevla-models fit-h5`."""
    from cerevla_data.cli import main as data_main
    from cerevla_data.rollout.frames import frames_from_runs
    from cerevla_data.sim.twin import Twin
    from cerevla_models.cli import main as models_main

    d = tmp_path_factory.mktemp("h5")
    frames_from_runs(Twin(), [1, 2], "frr", max_ticks=140).write_parquet(d / "frames.parquet")
    assert data_main(["label", str(d / "frames.parquet"), "--out", str(d / "labels.parquet"), "--workers", "1"]) == 0
    assert models_main(["fit-h5", str(d / "labels.parquet"), "--out", str(d / "h5"), "--folds", "0"]) == 0
    return d / "h5" / "h5.json"


def test_run_cerevla_on_the_twin_end_to_end(tmp_path, h5_path, capsys):
    argv = ["run", "--robot.type=sim", "--seed=2", "--mode=cerevla", "--residual.type=noisy_expert",
            f"--h5={h5_path}", "--realtime=false",
            "--max_ticks=90", f"--log.dir={tmp_path}", "--log.name=twin", "--json"]
    assert main(argv) == 0
    s = _last_json(capsys)
    assert s["ticks"] == 90 and s["stop_reason"] == "max_ticks" and s["exit_code"] == 0 and s["fault"] is False
    assert s["mode"] == "cerevla" and s["robot"] == "sim" and s["policy"] == "scripted" and s["residual"] == "noisy_expert"
    assert s["residual_source"]["stand_in"] is True
    assert s["success"] is False and s["replans"] == 90 // 5  # max_ticks: no success; a chunk every 5 ticks
    assert 0 < s["vetoes"] < 90 and s["evaluator_errors"] == 0
    assert s["log"]["path"] == str(tmp_path / "twin.mcap") and s["log"]["closed"] and s["log"]["dropped"] == 0
    assert json.loads((tmp_path / "twin.summary.json").read_text())["vetoes"] == s["vetoes"]

    with open(tmp_path / "twin.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {sc.name: sc for sc in summary.schemas.values()}
        assert schemas["cerevla.Tick"].encoding == "jsonschema"
        assert json.loads(schemas["cerevla.Tick"].data)["type"] == "object"
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert topics[TICK_TOPIC].message_encoding == "json"
        ticks, runs = [], []
        for _, channel, message in reader.iter_messages():
            (ticks if channel.topic == TICK_TOPIC else runs).append(json.loads(message.data))
    assert len(ticks) == 90 and [t["frame_index"] for t in ticks] == list(range(90))
    assert all(TICK_FIELDS <= set(t) for t in ticks)
    assert [r["kind"] for r in runs] == ["config", "summary"] and runs[1]["data"]["vetoes"] == s["vetoes"]
    assert sum(t["veto"] for t in ticks) == s["vetoes"]
    for t in ticks:
        assert len(t["observation"]["state"]) == 6 and len(t["observation"]["env_state"]) == 6
        assert t["q1"] is not None and t["qK"] is not None and t["timings"]["ev_total_ms"] >= 0
        a_g = np.array(t["a_G"])
        np.testing.assert_allclose(a_g, t["a_N"] if t["veto"] else t["a_S"], atol=1e-4)  # float32 rounding
        np.testing.assert_allclose(t["a_exec"], a_g, atol=1e-4)  # gentle twin: the safety layer lets it through


def test_base_and_frr_reproduce_the_rollout_runner(tmp_path, capsys):
    """Same twin, seed and policies: the deploy loop executes what `cerevla_data.rollout.runner` does."""
    from cerevla_data.rollout.runner import Runner
    from cerevla_data.sim.twin import Twin

    runner = Runner(Twin(), "noisy_expert")
    for mode, seed in (("base", 1), ("frr", 2)):
        ref = runner.run(seed, mode)
        argv = ["run", "--robot.type=sim", f"--seed={seed}", f"--mode={mode}", "--realtime=false",
                "--perception.source=truth",
                "--residual.type=noisy_expert",
                "--max_ticks=600", f"--log.dir={tmp_path}", "--json"]
        assert main(argv) == 0
        s = _last_json(capsys)
        assert (s["success"], s["ticks"]) == (ref.success, ref.ticks)
        assert s["stop_reason"] == ("success" if ref.success else "max_ticks")


def test_bad_config_is_one_line_exit_2(tmp_path, capsys, h5_path):
    bad = [
        ["--robot.type=bogus"],
        ["--mode=fast"],
        ["--fps=abc"],
        ["--no_such_flag=1"],
        ["--mode=cerevla", "--residual.type=noisy_expert"],  # no --h5
        ["--mode=cerevla", "--residual.type=noisy_expert", f"--h5={tmp_path / 'missing.json'}"],
        ["--mode=frr"],  # no residual: the stand-in is only ever used by name
        ["--robot.type=so101_follower", "--mode=frr", "--residual.type=noisy_expert"],  # the stand-in needs the twin
        ["--robot.type=so101_follower", "--policy.path=/nonexistent", "--mode=base"],
        ["--mode=base", "--safety.max_step=-1"],
        ["--mode=base", "--safety.low=[-150,-100,-100,-100,-100,0]"],
        ["--mode=frr", "--residual.type=frr"],  # no --residual.path
        ["--mode=cerevla", "--residual.type=noisy_expert", f"--h5={tmp_path}"],  # a folder, not the h5.json
    ]
    (tmp_path / "not_h5.json").write_text("{}")
    bad.append(["--mode=cerevla", "--residual.type=noisy_expert", f"--h5={tmp_path / 'not_h5.json'}"])
    for flags in bad:
        code = main(["run", "--realtime=false", "--max_ticks=3", f"--log.dir={tmp_path / 'logs'}", *flags])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, flags
        assert len(err) == 1 and err[0].startswith("cerevla-deploy: error: "), (flags, err)
    assert main(["walk"]) == 2
    assert not list((tmp_path / "logs").glob("*.mcap")) if (tmp_path / "logs").exists() else True


class _ClockRobot:
    """A robot whose every tick costs `work` seconds of a fake clock (tick 7 costs 3 periods)."""

    name, is_sim, use_degrees = "clock", False, False

    def __init__(self, clock):
        self.clock, self.q, self.sent = clock, np.zeros(6), 0

    def connect(self):
        pass

    def get_observation(self):
        return RobotObs(self.q.copy(), {})

    def send_action(self, goal):
        self.sent += 1
        self.clock.t += 0.1 if self.sent == 8 else 0.01
        self.q = np.asarray(goal, dtype=np.float64)
        return goal

    def disconnect(self):
        pass

    def is_success(self):
        return None

    def time_up(self):
        return False


class _Clock:
    def __init__(self):
        self.t = 100.0
        self.sleeps = []

    def __call__(self):
        return self.t

    def sleep(self, dt):
        assert dt > 0
        self.sleeps.append(dt)
        self.t += dt


class _Hold:
    name = "hold"

    def reset(self, seed):
        pass

    def chunk(self, obs):
        return np.tile(obs.state + 1.0, (50, 1))


def test_pacing_monotonic_deadlines_and_overruns():
    clock = _Clock()
    robot = _ClockRobot(clock)
    step = TickStep(MODES["base"], _Hold(), safety=SafetyLayer.default())
    loop = ControlLoop(robot, step, None, DeployConfig(mode="base", fps=30, max_ticks=30), sleep=clock.sleep, clock=clock)
    s = loop.run()
    assert s["ticks"] == 30 and s["overruns"] == 1 and s["stop_reason"] == "max_ticks"
    assert len(clock.sleeps) == 28  # every tick but the overrun and the last (the hold adds no sleep)
    np.testing.assert_allclose(clock.sleeps[0], 1 / 30 - 0.01)
    # 30 ticks at 30 Hz with one 0.1 s tick re-anchoring the schedule: 28 periods + the long tick
    assert 29.0 / (28 / 30 + 0.1) == pytest.approx(s["effective_hz"], rel=1e-3)


def test_realtime_on_the_twin_is_never_faster_than_fps(tmp_path, capsys):
    argv = ["run", "--robot.type=sim", "--perception.source=truth", "--mode=base", "--fps=60", "--max_ticks=30",
            f"--log.dir={tmp_path}", "--json"]
    assert main(argv) == 0
    s = _last_json(capsys)
    assert s["ticks"] == 30 and s["realtime"] is True
    assert s["effective_hz"] <= 61.0  # never faster than fps (how much slower depends on the machine)
    assert s["seconds"] >= 29 / 60


def test_log_never_blocks_and_counts_drops(tmp_path):
    import threading

    gate = threading.Event()

    class SlowLog(RunLog):
        def _drain(self):
            gate.wait()
            super()._drain()

    log = SlowLog(tmp_path / "slow.mcap", queue_size=3)
    # The writer is stuck on the gate: had tick() waited for room, this would never return.
    accepted = [log.tick({"frame_index": i, "a_N": np.full(6, np.nan)}) for i in range(50)]
    assert sum(accepted) == 3 and log.dropped == 47
    gate.set()
    assert log.close()
    ticks = read_ticks(tmp_path / "slow.mcap")
    assert [t["frame_index"] for t in ticks] == [0, 1, 2] and ticks[0]["a_N"] == [None] * 6  # NaN -> null


def test_lerobot_policy_checkpoint_drives_the_twin(tmp_path, capsys):
    """`--policy.path`: a LeRobot ACT checkpoint (random weights), loaded with LeRobot's own from_pretrained."""
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy
    from lerobot.policies.factory import make_pre_post_processors

    cfg = ACTConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (6,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (6,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))},
        chunk_size=10, n_action_steps=10, dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1,
        n_decoder_layers=1, use_vae=False, pretrained_backbone_weights=None, device="cpu",
    )
    torch.manual_seed(0)
    stats = {"observation.state": {"mean": torch.zeros(6), "std": torch.full((6,), 30.0)},
             "observation.environment_state": {"mean": torch.zeros(6), "std": torch.ones(6)},
             "action": {"mean": torch.tensor([0.0, -30.0, 30.0, 50.0, 0.0, 20.0]), "std": torch.full((6,), 5.0)}}
    pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
    ckpt = tmp_path / "act"
    ACTPolicy(cfg).save_pretrained(ckpt)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    argv = ["run", "--robot.type=sim", "--mode=base", f"--policy.path={ckpt}", "--realtime=false", "--max_ticks=12",
            f"--log.dir={tmp_path}", "--log.name=act", "--json"]
    assert main(argv) == 0
    s = _last_json(capsys)
    assert s["policy"] == "lerobot" and s["ticks"] == 12 and s["replans"] == 3 and s["stop_reason"] == "max_ticks"
    ticks = read_ticks(tmp_path / "act.mcap")
    assert [t["replanned"] for t in ticks] == [True, False, False, False, False] * 2 + [True, False]
    state = np.array([t["observation"]["state"] for t in ticks])
    sent = np.array([t["a_exec"] for t in ticks])
    assert np.all(np.abs(sent - state) <= np.array([10.0] * 5 + [50.0]) + 1e-6)  # default max_step


def test_sim_robot_interface():
    robot = SimRobot(seed=4)
    robot.connect()
    obs = robot.get_observation()
    assert obs.state.shape == (6,) and obs.eef_pos.shape == (3,) and obs.env_state.shape == (6,)
    assert set(obs.raw) >= {"shoulder_pan.pos", "gripper.pos"} and obs.stage == 0
    robot.send_action(obs.state)
    assert robot.twin.tick == 1 and robot.is_success() is False
    robot.disconnect()


@pytest.fixture(scope="module")
def frr_checkpoint(tmp_path_factory) -> Path:
    """A tiny untrained FRR checkpoint (`cerevla_models.frr`), enough to exercise the residual path."""
    import torch
    from cerevla_models.frr import FRRConfig, FRRModel

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("frr") / "ckpt"
    cfg = FRRConfig(hidden_dim=32, flow_width=32, flow_blocks=1, time_embed_dim=16, n_candidates=2, heun_steps=1)
    FRRModel(cfg).save_pretrained(path)
    return path


def test_frr_residual_checkpoint_on_the_twin(tmp_path, h5_path, frr_checkpoint, capsys):
    argv = ["run", "--robot.type=sim", "--mode=cerevla", "--residual.type=frr", f"--residual.path={frr_checkpoint}",
            f"--h5={h5_path}", "--realtime=false", "--max_ticks=20", f"--log.dir={tmp_path}", "--json"]
    assert main(argv) == 0
    s = _last_json(capsys)
    assert s["residual"] == "frr" and s["ticks"] == 20 and s["stop_reason"] == "max_ticks"
    assert s["nonfinite"]["native"] == 0 and s["tick_parts_ms"]["residual_ms"] > 0


def test_bench_realtime_runs_the_command_it_measures(h5_path, frr_checkpoint, capsys, monkeypatch):
    """benchmarks/bench_realtime.py end to end at a toy size: its flags reach `cerevla-deploy run`
    and its last line carries the figures benchmarks/README.md quotes."""
    import runpy
    import sys

    monkeypatch.setattr(sys, "argv", ["bench_realtime.py", "--frr", str(frr_checkpoint), "--h5", str(h5_path),
                                      "--perception.source", "truth", "--ticks", "12"])
    runpy.run_path(str(Path(__file__).parents[1] / "benchmarks" / "bench_realtime.py"), run_name="__main__")
    s = _last_json(capsys)
    assert s["perception"] == "truth" and s["realtime"]["ticks"] == 12 and s["unpaced"]["ticks"] == 12
    assert s["hz"] > 0 and 0 <= s["overrun_rate"] <= 1 and s["tick_p99_ms"] > 0
    assert s["render_ms_median"] is None  # nothing rendered with the truth source


def test_governor_thresholds_file_and_explicit_flags(tmp_path):
    from cerevla_data.config.sections import GovernorSection
    from cerevla_data.errors import InputError
    from cerevla_models.consequence.thresholds import governor_config

    f = tmp_path / "thresholds.json"
    f.write_text(json.dumps({"governor": {"tau1": 0.5, "tauK": -0.2, "delta": 0.003, "d_min": 0.1}}))
    cfg = governor_config(GovernorSection(tau1=9.0, thresholds=str(f)))
    assert (cfg.tau1, cfg.tauK, cfg.delta, cfg.d_min) == (9.0, -0.2, 0.003, 0.1)
    f.write_text("[1, 2]")
    with pytest.raises(InputError):
        governor_config(GovernorSection(thresholds=str(f)))


def test_sigint_on_a_real_time_run_stops_safely(tmp_path):
    """A real Ctrl-C (SIGINT) to the console command: safe stop, log closed, summary, exit 130."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "cerevla_deploy.control.cli", "run", "--robot.type=sim", "--perception.source=truth", "--mode=base",
           "--max_ticks=100000",
           "--robot.stop_on_success=false", f"--log.dir={tmp_path}", "--log.name=sig", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "HF_HUB_OFFLINE": "1"})
    deadline = time.monotonic() + 60
    while not (tmp_path / "sig.mcap.part").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # some ticks at 30 Hz
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stop_reason"] == "interrupted" and s["shutdown"]["held"] and s["shutdown"]["disconnected"]
    assert s["log"]["closed"] and (tmp_path / "sig.mcap").is_file() and not (tmp_path / "sig.mcap.part").exists()
    assert len(read_ticks(tmp_path / "sig.mcap")) == s["ticks"] > 0
    assert json.loads((tmp_path / "sig.summary.json").read_text())["exit_code"] == 130
