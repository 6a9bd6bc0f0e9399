"""`cerevla-deploy run ...`: the governed control loop on the SO-101 (LeRobot) or the MuJoCo twin.

    cerevla-deploy run --robot.type=sim --mode=cerevla --h5=DIR/h5.json --realtime=false --max_ticks=600 --json
    cerevla-deploy run --robot.type=so101_follower --robot.port=/dev/ttyACM0 --robot.id=my_arm \
        --policy.path=CKPT --residual.type=frr --residual.path=FRR --h5=DIR/h5.json --mode=cerevla

Flags are draccus (LeRobot style): see `cerevla-deploy run --help` and
`cerevla_deploy.control.configuration_deploy`. Exit codes: 0 normal stop, 1 fault (policy stall, lost
bus, ...), 2 bad configuration (one line), 130 Ctrl-C. `--json` prints the summary as one JSON
line last; the summary is also written next to the MCAP log as NAME.summary.json.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import draccus

from cerevla_data.config.command import Command, Tool
from cerevla_data.errors import InputError
from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.runtime.sources import describe
from cerevla_data.runtime.tick import TickStep
from cerevla_deploy.control.configuration_deploy import DeployConfig
from cerevla_deploy.control.loop import ControlLoop
from cerevla_deploy.control.policies import make_nominal, make_residual
from cerevla_deploy.control.robots import make_robot
from cerevla_deploy.control.runlog import RunLog
from cerevla_models.consequence.evaluator import GovernedEvaluator
from cerevla_models.consequence.thresholds import governor_config

PROG = "cerevla-deploy"
_HARD_EXIT = False  # the console script may leave with os._exit after a policy stall (`main`)


def _governor_dict(gov) -> dict[str, float]:
    return {k: getattr(gov, k) for k in ("tau1", "tauK", "delta", "d_min")}


def _run_name(cfg) -> str:
    if cfg.log.name:
        return cfg.log.name
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return f"{cfg.robot.type}-{cfg.mode}-{stamp}"


def build_step(cfg, robot):
    """The tick step of a validated `DeployConfig` on a robot: its mode, sources, evaluator, safety."""

    evaluator = None
    if cfg.uses_evaluator:
        perception = cfg.perception.source if cfg.is_sim else ("estimator" if cfg.perception.config else "none")
        config = governor_config(cfg.governor, cfg.execution_mode.name)
        evaluator = GovernedEvaluator.load(cfg.h5, h1=cfg.governor.h1, config=config,
                                           perception=perception, gates=cfg.execution_mode.gates)
    nominal = make_nominal(cfg, robot)
    residual = make_residual(cfg, robot, nominal)
    safety = SafetyLayer.from_config(cfg.safety, use_degrees=robot.use_degrees)
    return TickStep(cfg.execution_mode, nominal, residual, evaluator, safety, cfg.policy.replan_every)


def build_loop(cfg, progress=None):
    """Every part of a run from a validated `DeployConfig` (InputError for bad inputs)."""

    gov = governor_config(cfg.governor, cfg.execution_mode.name)
    robot = make_robot(cfg)
    step = build_step(cfg, robot)
    log = summary_path = None
    name = _run_name(cfg)
    if cfg.log.enabled:
        folder = Path(cfg.log.dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(folder, f"cannot create the log folder ({err.strerror})") from None
        base = name
        for i in range(1, 1000):
            if not (folder / f"{name}.mcap").exists() and not (folder / f"{name}.mcap.part").exists():
                break
            name = f"{base}-{i}"
        encoded = draccus.encode(cfg)
        try:
            log = RunLog(folder / f"{name}.mcap", cfg.log.queue_size,
                         metadata={"mode": cfg.mode, "robot": cfg.robot.type, "fps": str(cfg.fps)})
        except OSError as err:
            raise InputError(folder / f"{name}.mcap", f"cannot write the run log ({err.strerror})") from None
        log.run_message("config", {"config": encoded, "governor": _governor_dict(gov)})
        summary_path = folder / f"{name}.summary.json"
    extra = {"robot": cfg.robot.type, "run": name, "use_degrees": robot.use_degrees, "policy": step.nominal.name,
             "residual": None if step.residual is None else step.residual.name,
             "residual_source": describe(step.residual),
             "governor": _governor_dict(gov) if step.evaluator is not None else None}
    if cfg.is_sim:
        extra["seed"] = cfg.seed
    return ControlLoop(robot, step, log, cfg, summary_path=summary_path, extra_summary=extra, progress=progress)


def _report(s: dict[str, Any]) -> list[str]:
    hz = "n/a" if s["effective_hz"] is None else f"{s['effective_hz']:.1f}"
    lines = [f"{s['robot']} {s['mode']}: {s['ticks']} ticks, {hz} Hz effective "
             f"({'real time' if s['realtime'] else 'as fast as possible'} at {s['fps']:g} fps), "
             f"{s['overruns']} overruns, {s['vetoes']} vetoes; stop: {s['stop_reason']}"
             + (f" ({s['stop_detail']})" if s.get("stop_detail") else "")]
    if s.get("success") is not None:
        lines.append(f"success: {s['success']}")
    t = s["tick_ms"]
    if t["mean"] is not None:
        lines.append(f"tick work: mean {t['mean']:.2f} ms, p99 {t['p99']:.2f} ms, max {t['max']:.2f} ms")
    if s.get("log"):
        lines.append(f"log: {s['log']['path']} ({s['log']['ticks_written']} ticks, {s['log']['dropped']} dropped)"
                     + ("" if s["log"]["closed"] else f" NOT CLOSED: {s['log']['error']}"))
    return lines


def _threads(n: int):
    """numpy BLAS threads for the run (restored after it)."""
    if n <= 0:
        from contextlib import nullcontext

        return nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n, user_api="blas")


def _torch_threads(n: int) -> int | None:
    """Set torch's intra-op threads when a model brought torch in; returns the previous count."""
    if n > 0 and "torch" in sys.modules:
        import torch

        previous = torch.get_num_threads()
        torch.set_num_threads(n)
        return previous
    return None


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (docker stop, systemd) stops like Ctrl-C: safe stop, log closed, exit 130."""
    def handler(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


CONFIG = DeployConfig


def handle(cfg: DeployConfig) -> dict:
    """One run of the loop; the summary's `exit_code` is the process's (0, 1 fault stop, 130)."""
    bar = None
    if not cfg.json:
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_ticks, desc=f"{PROG} {cfg.mode}", unit="tick", disable=None, leave=False)
    try:
        with _threads(cfg.threads), _sigterm_as_interrupt():
            loop = build_loop(cfg, progress=None if bar is None else bar.update)
            previous = _torch_threads(cfg.threads)
            try:
                summary = loop.run()
            finally:
                if previous is not None:
                    sys.modules["torch"].set_num_threads(previous)
    finally:
        if bar is not None:
            bar.close()
    if not cfg.json:
        for line in _report(summary):
            print(line)
    if summary["exit_code"]:
        print(f"{PROG}: stopped: {summary['stop_reason']}" + (f": {summary['stop_detail']}" if summary.get("stop_detail") else ""),
              file=sys.stderr)
    if _HARD_EXIT and summary["shutdown"].get("worker_abandoned"):
        # A stalled model call still runs on a daemon thread; interpreter shutdown under it can
        # abort (torch: "terminate called ...", exit 134). Robot and log are closed: leave now.
        if cfg.json:
            print(json.dumps(summary, sort_keys=True, default=str))
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(summary["exit_code"])
    return summary


TOOL = Tool(PROG, "The governed control loop on the SO-101 (LeRobot) or the MuJoCo twin; MCAP run logs.", (
    Command("run", "cerevla_deploy.control.cli"),
    Command("calibrate-camera", "cerevla_deploy.control.calibrate"),
))


def main(argv: list[str] | None = None) -> int:
    global _HARD_EXIT
    _HARD_EXIT = argv is None  # the console script, not a caller in this process
    return TOOL.main(argv)


if __name__ == "__main__":
    sys.exit(main())
