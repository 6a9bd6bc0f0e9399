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

from cerevla_data.errors import InputError

PROG = "cerevla-deploy"
USAGE = f"""usage: {PROG} run [--robot.type=sim|so101_follower ...] [--mode=MODE (base, frr, cerevla, vla_corrector, future_rtc@D, ...)] [--json]
       {PROG} calibrate-camera --images=DIR --pose_image=FILE --board.origin=[x,y] [--board.* ...] --out=FILE

The governed control loop on the SO-101 (LeRobot) or the MuJoCo twin; MCAP run logs.
`{PROG} run --help` lists every flag."""

_BARE_BOOLS = ("--json", "--realtime")
# `--SECTION.path=...` without `--SECTION.type` picks the choice that has a path.
_PATH_TYPES = {"policy": "lerobot", "residual": "frr"}
# Old spellings, kept for one release (a deprecation line each): whole flags, and flag names.
_RENAMED = {"--residual.type=stand_in": "--residual.type=noisy_expert"}
_RENAMED_KEYS = {"--governor.tauK": "--governor.tau_k"}
# GovernorConfig fields by their flag names (the flag is spelled like cerevla-eval's).
_GOVERNOR_FIELDS = {"tau1": "tau1", "tau_k": "tauK", "delta": "delta", "d_min": "d_min"}


def _normalize(argv: list[str]) -> list[str]:
    """Bare boolean switches (`--json`) become `--json=true` for draccus; a `--policy.path` or
    `--residual.path` without a type implies the type that takes a path; renamed values map onto
    their new spelling with a deprecation line."""
    out = []
    for a in argv:
        key, eq, value = a.partition("=")
        if key in _RENAMED_KEYS:
            print(f"{PROG}: warning: {key} is deprecated; use {_RENAMED_KEYS[key]}", file=sys.stderr)
            a = _RENAMED_KEYS[key] + eq + value
        if a in _RENAMED:
            print(f"{PROG}: warning: {a} is deprecated; use {_RENAMED[a]}", file=sys.stderr)
            a = _RENAMED[a]
        out.append(f"{a}=true" if a in _BARE_BOOLS else a)
    keys = {a.split("=", 1)[0] for a in out}
    for section, kind in _PATH_TYPES.items():
        if f"--{section}.path" in keys and f"--{section}.type" not in keys:
            out.insert(0, f"--{section}.type={kind}")
    return out


def _explicit(argv: list[str]) -> set[str]:
    return {a[2:].split("=", 1)[0] for a in argv if a.startswith("--")}


def governor_config(section, explicit: set[str], mode: str = "cerevla"):
    """GovernorConfig from the flags; `--governor.thresholds=FILE` (the mode's own row where the
    file has one) fills what no flag gave."""
    from cerevla_models.consequence.governor import GovernorConfig
    from cerevla_models.consequence.thresholds import read_thresholds

    values = {field: getattr(section, flag) for flag, field in _GOVERNOR_FIELDS.items()}
    flag_of = {field: flag for flag, field in _GOVERNOR_FIELDS.items()}
    if section.thresholds:
        for k, v in read_thresholds(section.thresholds).for_mode(mode).items():
            if f"governor.{flag_of.get(k, k)}" not in explicit:
                values[k] = v
    return GovernorConfig(**values)


def _governor_dict(gov) -> dict[str, float]:
    return {k: getattr(gov, k) for k in ("tau1", "tauK", "delta", "d_min")}


def _run_name(cfg) -> str:
    if cfg.log.name:
        return cfg.log.name
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    return f"{cfg.robot.type}-{cfg.mode}-{stamp}"


def build_step(cfg, robot, explicit: set[str] = frozenset()):
    """The tick step of a validated `DeployConfig` on a robot: its mode, sources, evaluator, safety."""
    from cerevla_data.runtime.safety import SafetyLayer
    from cerevla_data.runtime.tick import TickStep
    from cerevla_deploy.control.policies import make_nominal, make_residual

    evaluator = None
    if cfg.uses_evaluator:
        from cerevla_models.consequence.evaluator import GovernedEvaluator

        perception = cfg.robot.perception if cfg.is_sim else ("estimator" if cfg.robot.perception else "none")
        config = governor_config(cfg.governor, explicit, cfg.execution_mode.name)
        evaluator = GovernedEvaluator.load(cfg.h5, h1=cfg.governor.h1, config=config,
                                           perception=perception, gates=cfg.execution_mode.gates)
    nominal = make_nominal(cfg, robot)
    residual = make_residual(cfg, robot, nominal)
    safety = SafetyLayer.from_config(cfg.safety, use_degrees=robot.use_degrees)
    return TickStep(cfg.execution_mode, nominal, residual, evaluator, safety, cfg.policy.replan_every)


def build_loop(cfg, explicit: set[str] = frozenset(), progress=None):
    """Every part of a run from a validated `DeployConfig` (InputError for bad inputs)."""
    import draccus

    from cerevla_data.runtime.sources import describe
    from cerevla_deploy.control.loop import ControlLoop
    from cerevla_deploy.control.robots import make_robot
    from cerevla_deploy.control.runlog import RunLog

    gov = governor_config(cfg.governor, explicit, cfg.execution_mode.name)
    robot = make_robot(cfg.robot)
    step = build_step(cfg, robot, explicit)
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
        extra["seed"] = cfg.robot.seed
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


def run_command(argv: list[str], hard_exit: bool = False) -> int:
    from cerevla_deploy.control.configuration_deploy import parse_config

    argv = _normalize(argv)
    cfg = parse_config(argv)
    bar = None
    if not cfg.json:
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_ticks, desc=f"{PROG} {cfg.mode}", unit="tick", disable=None, leave=False)
    try:
        with _threads(cfg.threads), _sigterm_as_interrupt():
            loop = build_loop(cfg, _explicit(argv), progress=None if bar is None else bar.update)
            previous = _torch_threads(cfg.threads)
            try:
                summary = loop.run()
            finally:
                if previous is not None:
                    sys.modules["torch"].set_num_threads(previous)
    finally:
        if bar is not None:
            bar.close()
    if cfg.json:
        print(json.dumps(summary, sort_keys=True, default=str))
    else:
        for line in _report(summary):
            print(line)
    if summary["exit_code"]:
        print(f"{PROG}: stopped: {summary['stop_reason']}" + (f": {summary['stop_detail']}" if summary.get("stop_detail") else ""),
              file=sys.stderr)
    if hard_exit and summary["shutdown"].get("worker_abandoned"):
        # A stalled model call still runs on a daemon thread; interpreter shutdown under it can
        # abort (torch: "terminate called ...", exit 134). Robot and log are closed: leave now.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(summary["exit_code"])
    return summary["exit_code"]


def main(argv: list[str] | None = None) -> int:
    console = argv is None  # the console script: may leave with os._exit after a policy stall
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command not in ("run", "calibrate-camera"):
        print(f"{PROG}: error: unknown command {command!r} (expected: run, calibrate-camera)", file=sys.stderr)
        return 2
    try:
        if command == "calibrate-camera":
            from cerevla_deploy.control.calibrate import main as calibrate_main

            return calibrate_main(rest)
        return run_command(rest, hard_exit=console)
    except InputError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
