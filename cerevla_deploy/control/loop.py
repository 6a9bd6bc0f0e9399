"""The real-time control loop around the one tick step (`cerevla_data.runtime.tick.TickStep`):

    observe -> propose (nominal chunk every R ticks + residual, on a worker thread under a
    deadline) -> decide (native, evidence, governor, safety) -> send_action -> log -> pace

Every mode of `cerevla_data.runtime.modes` runs through the same step; the twin's
`cerevla-eval` runs it too, so a seed and mode execute the same actions here and there.
Pacing: `time.monotonic()` deadlines at `fps` (sleep to the next deadline; a tick that ends past
its deadline is an overrun and re-anchors the schedule, so there is no catch-up burst);
`realtime=False` runs as fast as possible (the twin).

Stops. Every stop is a safe stop: hold the present position (send it as the goal), then
disconnect the robot (LeRobot's disconnect disables torque when the robot's config says so),
then close the log and write the summary. Reasons (`STOP_REASONS`):
normal `max_ticks`, `success` (twin), `time_limit` (twin); `interrupted` (Ctrl-C, exit 130);
faults (exit 1): `policy_stall` (a model call ran past its deadline; it runs in a worker
thread), `policy_error`, `bus_lost` (get_observation / send_action raised),
`bad_observation` (non-finite joint reading), `connect_failed`, `internal_error`.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, Callable

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.tick import Tick, TickStep
from cerevla_deploy.control.runlog import write_summary

NORMAL_STOPS = ("max_ticks", "success", "time_limit")
FAULT_STOPS = ("policy_stall", "policy_error", "bus_lost", "bad_observation", "connect_failed", "internal_error")
STOP_REASONS = NORMAL_STOPS + ("interrupted",) + FAULT_STOPS


def exit_code(stop_reason: str, log_ok: bool = True) -> int:
    if stop_reason == "interrupted":
        return 130
    if stop_reason in FAULT_STOPS or not log_ok:
        return 1
    return 0


class PolicyStall(Exception):
    """A model call did not return before its deadline."""


class _Stop(Exception):
    """Ends the tick loop with a stop reason (raised by the steps of a tick)."""

    def __init__(self, reason: str, detail: str | None = None):
        super().__init__(reason)
        self.reason, self.detail = reason, detail


class _Job:
    __slots__ = ("fn", "args", "done", "result", "error")

    def __init__(self, fn, args):
        self.fn, self.args = fn, args
        self.done = threading.Event()
        self.result = None
        self.error: BaseException | None = None


class DeadlineWorker:
    """Runs model calls on a daemon thread so the loop can give up on one that stalls.

    A stalled call cannot be killed; after a stall the worker is abandoned (daemon: it never
    blocks the process from exiting) and the loop stops.
    """

    def __init__(self, name: str = "cerevla-policy"):
        self._lock = threading.Condition()
        self._job: _Job | None = None
        self._closed = False
        self.stalled = False
        self._thread = threading.Thread(target=self._serve, name=name, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            with self._lock:
                while self._job is None and not self._closed:
                    self._lock.wait()
                if self._closed and self._job is None:
                    return
                job, self._job = self._job, None
            try:
                job.result = job.fn(*job.args)
            except BaseException as err:  # noqa: BLE001 - handed to the caller
                job.error = err
            job.done.set()

    def call(self, fn: Callable, *args, timeout: float):
        if self.stalled or self._closed:
            raise PolicyStall("worker unavailable")
        job = _Job(fn, args)
        with self._lock:
            self._job = job
            self._lock.notify()
        if not job.done.wait(timeout):
            self.stalled = True
            raise PolicyStall(f"model call exceeded its {timeout:.3g} s deadline")
        if job.error is not None:
            raise job.error
        return job.result

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify()
        if not self.stalled:
            self._thread.join(timeout=1.0)


def _pctl(values, q) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _render_ms(robot) -> dict | None:
    """Median / p99 of the twin's camera rendering per tick, where the robot renders (sim, estimator)."""
    ms = getattr(robot, "render_ms", None)
    return {"p50": _pctl(ms, 50), "p99": _pctl(ms, 99)} if ms else None


def _one_line(err: BaseException) -> str:
    return " ".join(f"{type(err).__name__}: {err}".split())


class ControlLoop:
    """Owns nothing it did not get: build it with `cerevla_deploy.control.cli.build_loop` or from parts.

    `cfg` is the run's `DeployConfig` (fps, max_ticks, realtime, the safety deadlines and
    warm-up) and stop-on-success a twin's robot config; the episode seed is the robot's own (the twin's).
    """

    def __init__(self, robot, step: TickStep, log, cfg, sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic, summary_path=None,
                 extra_summary: dict[str, Any] | None = None, progress: Callable[[int], Any] | None = None):
        self.robot, self.step, self.log, self.cfg = robot, step, log, cfg
        self.seed = getattr(robot, "seed", 0)
        self.stop_on_success = getattr(cfg.robot, "stop_on_success", False)
        self.sleep, self.clock = sleep, clock
        self.summary_path = summary_path
        self.progress = progress
        self.extra_summary = dict(extra_summary or {})
        self.ticks = 0
        self.overruns = 0
        self.starts: list[float] = []  # monotonic tick start times
        self.work_ms: list[float] = []
        self.parts: dict[str, list[float]] = {}  # name -> ms per tick
        self.stop_reason: str | None = None
        self.stop_detail: str | None = None
        self.stop_tick: int | None = None
        self.notice: tuple[int, str] | None = None  # (tick, text): perception's first notice
        self.shutdown: dict[str, Any] = {}
        self._present: np.ndarray | None = None
        self._connected = False

    def _stop(self, reason: str, detail: str | None = None) -> None:
        if self.stop_reason is None:
            self.stop_reason, self.stop_detail, self.stop_tick = reason, detail, self.ticks

    # ------------------------------------------------------------------------------- run
    def run(self) -> dict[str, Any]:
        """Run to a stop; always safe-stops the robot, closes the log and writes the summary."""
        worker = DeadlineWorker()
        t_run = self.clock()
        try:
            try:
                self.robot.connect()
                self._connected = True
                self.step.reset(self.seed)
                if self.cfg.safety.warmup_calls > 0:
                    self._warmup(worker)
                    self.step.reset(self.seed)
                self._ticks(worker)
            except _Stop as stop:
                self._stop(stop.reason, stop.detail)
        except KeyboardInterrupt:
            self._stop("interrupted", "KeyboardInterrupt")
        except Exception as err:  # a bug in the loop itself: still stop safely and close the log
            self._stop("connect_failed" if not self._connected else "internal_error", _one_line(err))
        finally:
            worker.close()
            if worker.stalled:  # its thread may still be inside the model call
                self.shutdown["worker_abandoned"] = True
            self._safe_stop()
        return self._finish(self.clock() - t_run)

    def _warmup(self, worker: DeadlineWorker) -> None:
        """First model calls are slow (lazy init, allocator, kernels): make them before tick 0,
        under `warmup_deadline_s`, on the initial observation; the robot does not move. One
        decision warms the evaluator too; the step is reset afterwards."""
        t0 = time.perf_counter()
        obs = self._observe()
        for _ in range(self.cfg.safety.warmup_calls):
            proposal = self._propose(worker, obs, self.cfg.safety.warmup_deadline_s, "warm-up: ")
        self.step.decide(0, obs, proposal)
        self.shutdown["warmup_ms"] = round((time.perf_counter() - t0) * 1e3, 3)

    def _ticks(self, worker: DeadlineWorker) -> None:
        period = 1.0 / self.cfg.fps
        deadline = None
        while self.ticks < self.cfg.max_ticks:
            t0 = self.clock()
            self.starts.append(t0)
            deadline = deadline or t0 + period
            p0 = time.perf_counter()
            obs = self._observe()
            p1 = time.perf_counter()
            tick = self.step.decide(self.ticks, obs, self._propose(worker, obs, self.cfg.safety.policy_deadline_s))
            p2 = time.perf_counter()
            self._send(tick)
            self.step.executed(tick.action)
            self.ticks += 1
            p3 = time.perf_counter()
            timings = {"obs_ms": (p1 - p0) * 1e3, "models_decide_ms": (p2 - p1) * 1e3, "send_ms": (p3 - p2) * 1e3,
                       **tick.timings}
            self._log(t0, obs, tick, timings)
            timings["log_ms"] = (time.perf_counter() - p3) * 1e3
            for k, v in timings.items():
                self.parts.setdefault(k, []).append(v)
            self.work_ms.append((time.perf_counter() - p0) * 1e3)
            if self.progress is not None:
                self.progress(1)
            self._episode_end()
            deadline = self._pace(t0, deadline, period)
        raise _Stop("max_ticks")

    # ---------------------------------------------------------------------- steps of a tick
    def _observe(self) -> RobotObs:
        try:
            obs = self.robot.get_observation()
        except (KeyboardInterrupt, _Stop):
            raise
        except Exception as err:
            raise _Stop("bus_lost", f"get_observation: {_one_line(err)}") from None
        present = np.asarray(obs.state, dtype=np.float64)
        if present.shape != (6,) or not np.all(np.isfinite(present)):
            raise _Stop("bad_observation", f"joint reading {present.tolist()}")
        self._present = present
        if obs.notice and self.notice is None:
            self.notice = (self.ticks, obs.notice)
            print(f"perception, tick {self.ticks}: {obs.notice}; the orange is unknown from here on, so the "
                  "nominal acts (fail-closed)", file=sys.stderr)
        return obs

    def _propose(self, worker: DeadlineWorker, obs: RobotObs, timeout: float, context: str = ""):
        try:
            return worker.call(self.step.propose, obs, timeout=timeout)
        except PolicyStall as err:
            raise _Stop("policy_stall", f"{context}{err}") from None
        except KeyboardInterrupt:
            raise
        except Exception as err:
            raise _Stop("policy_error", f"{context}{_one_line(err)}") from None

    def _send(self, tick: Tick) -> None:
        try:
            self.robot.send_action(tick.action)
        except KeyboardInterrupt:
            raise
        except Exception as err:
            raise _Stop("bus_lost", f"send_action: {_one_line(err)}") from None

    def _log(self, t0: float, obs: RobotObs, tick: Tick, timings: dict[str, float]) -> None:
        """One record per tick, to the MCAP log (never blocks) or a memory log."""
        if self.log is None:
            return
        dec = tick.decision
        if dec is not None:
            timings.update({f"ev_{k}": v for k, v in dec.timings._asdict().items()})
        self.log.tick({
            "frame_index": tick.index, "t": t0 - self.starts[0],
            "observation": {"state": obs.state, "eef_pos": obs.eef_pos, "env_state": obs.env_state, "stage": obs.stage,
                            "perception": obs.perception},
            "replanned": tick.replanned, "plan_age": tick.plan_age, "alpha": tick.alpha,
            "a_N": tick.a_nom, "a_S": tick.a_nat, "a_G": tick.a_gov, "a_exec": tick.action, "veto": tick.veto,
            "q1": None if dec is None else dec.q1, "qK": None if dec is None else dec.qK,
            "cf_norm": None if dec is None else dec.cf_norm, "reason": tick.reason, "notice": obs.notice,
            "safety": {"source": tick.safety.source, "limit_clipped": tick.safety.limit_clipped,
                       "step_clipped": tick.safety.step_clipped},
            "timings": timings,
        })

    def _episode_end(self) -> None:
        if self.stop_on_success and self.robot.is_success():
            raise _Stop("success")
        if self.robot.time_up():
            raise _Stop("time_limit")

    def _pace(self, t0: float, deadline: float, period: float) -> float | None:
        """Sleep to the next deadline; count overruns. Returns the next deadline."""
        now = self.clock()
        if not self.cfg.realtime:
            self.overruns += (now - t0) > period  # would have missed a real-time deadline
            return None
        if now > deadline:
            self.overruns += 1
            return now + period  # re-anchor: no catch-up burst
        if self.ticks < self.cfg.max_ticks:  # no sleep after the last tick
            self.sleep(deadline - now)
        return deadline + period

    # -------------------------------------------------------------------------- safe stop
    def _safe_stop(self) -> None:
        """Hold the present position, then disconnect. Best effort on a lost bus; never raises."""
        if not self._connected:
            return
        sd = self.shutdown
        present = self._present
        try:
            fresh = np.asarray(self.robot.get_observation().state, dtype=np.float64)
            if fresh.shape == (6,) and np.all(np.isfinite(fresh)):
                present = fresh
        except BaseException as err:  # noqa: BLE001 - the bus may be gone (or a second Ctrl-C)
            sd["hold_read_error"] = _one_line(err)
        if present is not None:
            try:
                self.robot.send_action(self.step.safety.hold(present))
                sd["held"] = True
            except BaseException as err:  # noqa: BLE001
                sd["held"] = False
                sd["hold_error"] = _one_line(err)
        try:
            self.robot.disconnect()
            sd["disconnected"] = True
        except BaseException as err:  # noqa: BLE001
            sd["disconnected"] = False
            sd["disconnect_error"] = _one_line(err)
        self._connected = False

    # ---------------------------------------------------------------------------- summary
    def _finish(self, seconds: float) -> dict[str, Any]:
        summary = self.summary(seconds)
        summary.update(self.extra_summary)
        if self.log is not None:
            try:
                self.log.run_message("summary", summary)
            except Exception:  # noqa: BLE001
                pass
            ok = self.log.close()
            summary["log"] = {"path": str(self.log.path), "closed": ok, "ticks_written": self.log.written,
                              "dropped": self.log.dropped, "error": self.log.error}
            summary["log_path"] = str(self.log.path)
        else:
            summary["log"] = summary["log_path"] = None
        log_ok = self.log is None or summary["log"]["closed"]
        summary["exit_code"] = exit_code(summary["stop_reason"], log_ok)
        if self.summary_path is not None:
            write_summary(summary, self.summary_path)
            summary["summary_path"] = str(self.summary_path)
        return summary

    def summary(self, seconds: float) -> dict[str, Any]:
        n, counts = self.ticks, self.step.counts
        starts = self.starts[:n]
        hz = (len(starts) - 1) / (starts[-1] - starts[0]) if len(starts) >= 2 and starts[-1] > starts[0] else None
        work = self.work_ms
        reason = self.stop_reason or "max_ticks"
        shutdown = dict(self.shutdown)
        if self.step.first_evaluator_error:
            shutdown["first_evaluator_error"] = self.step.first_evaluator_error
        return {
            "mode": self.step.mode.name,
            "ticks": n,
            "fps": self.cfg.fps,
            "realtime": self.cfg.realtime,
            "effective_hz": None if hz is None else round(hz, 3),
            "overruns": self.overruns,
            "overrun_rate": round(self.overruns / n, 5) if n else None,
            "vetoes": counts["vetoes"],
            "veto_rate": round(counts["vetoes"] / n, 4) if n else None,
            "shadow_vetoes": counts["shadow_vetoes"],
            "replans": counts["replans"],
            "success": self.robot.is_success() if getattr(self.robot, "is_sim", False) else None,
            "stop_reason": reason,
            "stop_detail": self.stop_detail,
            "stop_tick": self.stop_tick,
            "perception_notice": None if self.notice is None else {"tick": self.notice[0], "text": self.notice[1]},
            "fault": reason in FAULT_STOPS,
            "seconds": round(seconds, 4),
            "tick_ms": {"mean": round(float(np.mean(work)), 4) if work else None,
                        "p50": _pctl(work, 50), "p99": _pctl(work, 99), "max": max(work) if work else None},
            "tick_parts_ms": {k: round(float(np.mean(v)), 4) for k, v in self.parts.items() if v},
            "render_ms": _render_ms(self.robot),
            "nonfinite": {"nominal": counts["nonfinite_nominal"], "native": counts["nonfinite_native"]},
            "evaluator_errors": counts["evaluator_errors"],
            "safety": dict(self.step.safety.counts),
            "shutdown": shutdown,
        }
