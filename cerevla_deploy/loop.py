"""The governed control loop: one code path for every tick, every mode, every robot.

    observation -> nominal chunk (every R ticks) -> residual proposal a_S = a_N + alpha * delta
    -> GovernedEvaluator (H1, H5 -> eq:veto) -> a_G -> safety layer -> send_action -> log

Modes: `base` (a_N), `frr` (a_S with alpha = 1), `frr_mod` (a_S with the residual's alpha; the
evaluator runs in shadow: its evidence and would-be veto are logged, never applied), `cerevla`
(a_G). Pacing: `time.monotonic()` deadlines at `fps` (sleep to the next deadline; a tick that
ends past its deadline is an overrun and re-anchors the schedule, so there is no catch-up
burst); `realtime=False` runs as fast as possible (the twin).

Stops. Every stop is a safe stop: hold the present position (send it as the goal), then
disconnect the robot (LeRobot's disconnect disables torque when the robot's config says so),
then close the log and write the summary. Reasons (`STOP_REASONS`):
normal `max_ticks`, `success` (twin), `time_limit` (twin); `interrupted` (Ctrl-C, exit 130);
faults (exit 1): `policy_stall` (a model call ran past its deadline; it runs in a worker
thread), `policy_error`, `bus_lost` (get_observation / send_action raised),
`bad_observation` (non-finite joint reading), `connect_failed`, `internal_error`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from cerevla_deploy.safety import SafetyLayer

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


@dataclass
class LoopSettings:
    mode: str = "cerevla"
    fps: float = 30.0
    max_ticks: int = 600
    realtime: bool = True
    replan_every: int = 5
    policy_deadline_s: float = 0.5
    warmup_deadline_s: float = 60.0
    warmup: int = 2  # model calls before tick 0 (0: none)
    seed: int = 0
    stop_on_success: bool = True


@dataclass
class _Stats:
    ticks: int = 0
    vetoes: int = 0
    shadow_vetoes: int = 0
    replans: int = 0
    overruns: int = 0
    nonfinite_nominal: int = 0
    nonfinite_residual: int = 0
    evaluator_errors: int = 0
    starts: list = field(default_factory=list)  # monotonic tick start times
    work_ms: list = field(default_factory=list)
    parts: dict = field(default_factory=dict)  # name -> list of ms


def _pctl(values, q) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def _one_line(err: BaseException) -> str:
    return " ".join(f"{type(err).__name__}: {err}".split())


def _native(a_nom: np.ndarray, delta, alpha, safety: SafetyLayer) -> np.ndarray | None:
    """a_S = clip(a_N + alpha * delta) to the joint limits, or None for a non-finite / malformed output."""
    try:
        delta = np.asarray(delta, dtype=np.float64)
        alpha = float(alpha)
    except (TypeError, ValueError):
        return None
    if delta.shape != (6,) or not math.isfinite(alpha) or not np.all(np.isfinite(delta)):
        return None
    return np.clip(a_nom + alpha * delta, safety.low, safety.high)


class ControlLoop:
    """Owns nothing it did not get: build it with `build_loop` (CLI) or from parts (tests)."""

    def __init__(self, robot, nominal, residual, evaluator, safety: SafetyLayer, log, settings: LoopSettings,
                 sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic,
                 summary_path=None, extra_summary: dict[str, Any] | None = None,
                 progress: Callable[[int], Any] | None = None):
        if settings.mode not in ("base", "frr", "frr_mod", "cerevla"):
            raise ValueError(f"unknown mode {settings.mode!r}")
        if settings.mode != "base" and residual is None:
            raise ValueError(f"mode {settings.mode!r} needs a residual source")
        if settings.mode in ("cerevla",) and evaluator is None:
            raise ValueError("mode 'cerevla' needs a GovernedEvaluator")
        self.robot, self.nominal, self.residual, self.evaluator = robot, nominal, residual, evaluator
        self.safety, self.log, self.s = safety, log, settings
        self.sleep, self.clock = sleep, clock
        self.summary_path = summary_path
        self.progress = progress
        self.extra_summary = dict(extra_summary or {})
        self.stats = _Stats()
        self.stop_reason: str | None = None
        self.stop_detail: str | None = None
        self.stop_tick: int | None = None
        self.shutdown: dict[str, Any] = {}
        self._present: np.ndarray | None = None
        self._connected = False

    # ---------------------------------------------------------------------------- helpers
    def _time(self, name: str, ms: float) -> None:
        self.stats.parts.setdefault(name, []).append(ms)

    def _models(self, obs, need_chunk: bool, chunk, age: int):
        """Worker-thread body: the nominal chunk when due, then the residual proposal."""
        t0 = time.perf_counter()
        if need_chunk:
            chunk, age = np.asarray(self.nominal.chunk(obs), dtype=np.float64), 0
            if chunk.ndim != 2 or chunk.shape[1] != 6 or len(chunk) == 0:
                raise ValueError(f"nominal chunk must have shape (T, 6), got {chunk.shape}")
        t1 = time.perf_counter()
        delta, alpha = None, 0.0
        if self.residual is not None:
            delta, alpha = self.residual.propose(obs, chunk, age)
        t2 = time.perf_counter()
        return chunk, delta, alpha, (t1 - t0) * 1e3, (t2 - t1) * 1e3

    def _stop(self, reason: str, detail: str | None = None) -> None:
        if self.stop_reason is None:
            self.stop_reason, self.stop_detail, self.stop_tick = reason, detail, self.stats.ticks

    # ------------------------------------------------------------------------------- run
    def run(self) -> dict[str, Any]:
        """Run to a stop; always safe-stops the robot, closes the log and writes the summary."""
        s = self.s
        worker = DeadlineWorker()
        t_run = self.clock()
        try:
            try:
                self.robot.connect()
                self._connected = True
            except KeyboardInterrupt:
                raise
            except Exception as err:
                self._stop("connect_failed", _one_line(err))
            if self.stop_reason is None:
                self._reset()
                if s.warmup > 0:
                    self._warmup(worker)
                    self._reset()
            if self.stop_reason is None:
                self._ticks(worker)
        except KeyboardInterrupt:
            self._stop("interrupted", "KeyboardInterrupt")
        except Exception as err:  # a bug in the loop itself: still stop safely and close the log
            self._stop("internal_error", _one_line(err))
        finally:
            worker.close()
            if worker.stalled:  # its thread may still be inside the model call
                self.shutdown["worker_abandoned"] = True
            self._safe_stop()
        summary = self.summary(self.clock() - t_run)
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
            from cerevla_deploy.runlog import write_summary

            write_summary(summary, self.summary_path)
            summary["summary_path"] = str(self.summary_path)
        return summary

    def _reset(self) -> None:
        for part in (self.nominal, self.residual):
            if part is not None:
                part.reset(self.s.seed)
        if self.evaluator is not None:
            self.evaluator.reset()

    def _warmup(self, worker: DeadlineWorker) -> None:
        """First model calls are slow (lazy init, allocator, kernels): make them before tick 0,
        under `warmup_deadline_s`, on the initial observation; the robot does not move."""
        t0 = time.perf_counter()
        try:
            obs = self.robot.get_observation()
        except KeyboardInterrupt:
            raise
        except Exception as err:
            self._stop("bus_lost", f"get_observation: {_one_line(err)}")
            return
        try:
            for _ in range(self.s.warmup):
                chunk, delta, alpha, _, _ = worker.call(self._models, obs, True, None, 0,
                                                        timeout=self.s.warmup_deadline_s)
        except PolicyStall as err:
            self._stop("policy_stall", f"warm-up: {err}")
            return
        except KeyboardInterrupt:
            raise
        except Exception as err:
            self._stop("policy_error", f"warm-up: {_one_line(err)}")
            return
        if self.evaluator is not None and self.s.mode in ("cerevla", "frr_mod"):
            present = np.asarray(obs.state, dtype=np.float64)
            a_nom = np.asarray(chunk[0], dtype=np.float64)
            a_nat = a_nom if delta is None else _native(a_nom, delta, alpha, self.safety)
            tick = self._tick_input(0, obs, present, a_nom, a_nom if a_nat is None else a_nat, float(alpha), 0)
            warm_up = getattr(self.evaluator, "warm_up", None)  # steps once, then resets
            try:
                warm_up(tick) if warm_up is not None else self.evaluator.step(tick)
            except Exception:  # noqa: BLE001 - a failing evaluator fails closed in the ticks
                pass
        self.shutdown["warmup_ms"] = round((time.perf_counter() - t0) * 1e3, 3)

    def _ticks(self, worker: DeadlineWorker) -> None:
        s, st, robot = self.s, self.stats, self.robot
        period = 1.0 / s.fps
        governed = s.mode == "cerevla"
        use_eval = self.evaluator is not None and s.mode in ("cerevla", "frr_mod")
        chunk, age = None, 0
        deadline = None
        t_first = None
        while st.ticks < s.max_ticks:
            tick = st.ticks
            t0 = self.clock()
            if t_first is None:
                t_first = t0
            st.starts.append(t0)
            if deadline is None:
                deadline = t0 + period
            p0 = time.perf_counter()
            # -- observation
            try:
                obs = robot.get_observation()
            except KeyboardInterrupt:
                raise
            except Exception as err:
                self._stop("bus_lost", f"get_observation: {_one_line(err)}")
                return
            present = np.asarray(obs.state, dtype=np.float64)
            if present.shape != (6,) or not np.all(np.isfinite(present)):
                self._stop("bad_observation", f"joint reading {present.tolist()}")
                return
            self._present = present
            p1 = time.perf_counter()
            # -- models (worker thread, deadline)
            need_chunk = chunk is None or age >= min(s.replan_every, len(chunk))
            try:
                chunk, delta, alpha, chunk_ms, res_ms = worker.call(self._models, obs, need_chunk, chunk, age,
                                                                    timeout=s.policy_deadline_s)
            except PolicyStall as err:
                self._stop("policy_stall", str(err))
                return
            except KeyboardInterrupt:
                raise
            except Exception as err:
                self._stop("policy_error", _one_line(err))
                return
            if need_chunk:
                age = 0
                st.replans += 1
            p2 = time.perf_counter()
            # -- nominal and native actions
            a_nom = np.asarray(chunk[age], dtype=np.float64)
            nominal_ok = a_nom.shape == (6,) and bool(np.all(np.isfinite(a_nom)))
            if not nominal_ok:  # a non-finite nominal holds the present position, with no residual on top
                st.nonfinite_nominal += 1
                a_nom = SafetyLayer.hold(present)
            if self.residual is not None and not nominal_ok:
                alpha, a_nat, a_nat_for_eval = 0.0, a_nom, a_nom
            elif self.residual is not None:
                alpha = 1.0 if s.mode == "frr" else alpha
                a_nat = _native(a_nom, delta, alpha, self.safety)
                if a_nat is None:  # non-finite or malformed model output executes the nominal action
                    st.nonfinite_residual += 1
                    a_nat, a_nat_for_eval = a_nom, np.full(6, np.nan)  # the governor sees it non-finite
                    alpha = float(alpha) if isinstance(alpha, (int, float)) and math.isfinite(alpha) else 0.0
                else:
                    a_nat_for_eval = a_nat
                    alpha = float(alpha)
            else:
                alpha, a_nat, a_nat_for_eval = 0.0, a_nom, a_nom
            # -- evaluator + governor
            dec = None
            if use_eval:
                try:
                    dec = self.evaluator.step(self._tick_input(tick, obs, present, a_nom, a_nat_for_eval, alpha, age))
                except Exception as err:  # fail closed: the governor may only withhold the residual
                    st.evaluator_errors += 1
                    if st.evaluator_errors == 1:
                        self.shutdown["first_evaluator_error"] = _one_line(err)
            if governed:
                if dec is None:
                    veto, a_gov, reason = True, a_nom, "evaluator_error"
                else:
                    veto, a_gov, reason = bool(dec.veto), np.asarray(dec.action, dtype=np.float64), dec.reason
                st.vetoes += veto
            else:
                a_gov = a_nat
                veto, reason = False, s.mode
                if dec is not None:
                    st.shadow_vetoes += bool(dec.veto)
                    reason = f"shadow_{dec.reason}"
            p3 = time.perf_counter()
            # -- safety
            res = self.safety.filter(a_gov, a_nom, present)
            p4 = time.perf_counter()
            # -- send
            try:
                robot.send_action(res.action)
            except KeyboardInterrupt:
                raise
            except Exception as err:
                self._stop("bus_lost", f"send_action: {_one_line(err)}")
                return
            p5 = time.perf_counter()
            if use_eval and dec is not None:
                self.evaluator.record_executed(res.action)
            st.ticks += 1
            # -- log (never blocks)
            timings = {"obs_ms": (p1 - p0) * 1e3, "chunk_ms": chunk_ms, "residual_ms": res_ms,
                       "models_ms": (p2 - p1) * 1e3, "evaluator_ms": (p3 - p2) * 1e3,
                       "safety_ms": (p4 - p3) * 1e3, "send_ms": (p5 - p4) * 1e3}
            if dec is not None:
                timings.update({f"ev_{k}": v for k, v in dec.timings._asdict().items()})
            if self.log is not None:
                self.log.tick({
                    "frame_index": tick, "t": t0 - t_first,
                    "observation": {"state": present, "eef_pos": obs.eef_pos, "env_state": obs.env_state,
                                    "stage": obs.stage},
                    "replanned": need_chunk, "plan_age": age, "alpha": alpha,
                    "a_N": a_nom, "a_S": a_nat_for_eval, "a_G": a_gov, "a_exec": res.action, "veto": veto,
                    "q1": None if dec is None else dec.q1, "qK": None if dec is None else dec.qK,
                    "cf_norm": None if dec is None else dec.cf_norm, "reason": reason,
                    "safety": {"source": res.source, "limit_clipped": res.limit_clipped,
                               "step_clipped": res.step_clipped},
                    "timings": timings,
                })
            p6 = time.perf_counter()
            timings["log_ms"] = (p6 - p5) * 1e3
            for k, v in timings.items():
                self._time(k, v)
            st.work_ms.append((p6 - p0) * 1e3)
            if self.progress is not None:
                self.progress(1)
            age += 1
            # -- episode end (twin)
            if s.stop_on_success and robot.is_success():
                self._stop("success")
                return
            if robot.time_up():
                self._stop("time_limit")
                return
            # -- pacing
            now = self.clock()
            if not s.realtime:
                st.overruns += (now - t0) > period  # would have missed a real-time deadline
                deadline = None
            elif now > deadline:
                st.overruns += 1
                deadline = now + period  # re-anchor: no catch-up burst
            else:
                if st.ticks < s.max_ticks:  # no sleep after the last tick
                    self.sleep(deadline - now)
                deadline += period
        self._stop("max_ticks")

    def _tick_input(self, tick, obs, present, a_nom, a_nat, alpha, age):
        from cerevla_deploy.governed import TickInput

        return TickInput(frame_index=tick, state=present, action_nominal=a_nom, action_native=a_nat,
                         alpha=alpha, plan_age=age, eef_pos=obs.eef_pos, env_state=obs.env_state, stage=obs.stage)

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
                self.robot.send_action(SafetyLayer.hold(present))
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
    def summary(self, seconds: float) -> dict[str, Any]:
        st, s = self.stats, self.s
        n = st.ticks
        starts = st.starts[:n] if len(st.starts) >= n else st.starts
        hz = (len(starts) - 1) / (starts[-1] - starts[0]) if len(starts) >= 2 and starts[-1] > starts[0] else None
        work = st.work_ms
        reason = self.stop_reason or "max_ticks"
        parts = {k: round(float(np.mean(v)), 4) for k, v in st.parts.items() if v}
        return {
            "mode": s.mode,
            "ticks": n,
            "fps": s.fps,
            "realtime": s.realtime,
            "effective_hz": None if hz is None else round(hz, 3),
            "overruns": st.overruns,
            "vetoes": st.vetoes,
            "veto_rate": round(st.vetoes / n, 4) if n else None,
            "shadow_vetoes": st.shadow_vetoes,
            "replans": st.replans,
            "success": self.robot.is_success() if getattr(self.robot, "is_sim", False) else None,
            "stop_reason": reason,
            "stop_detail": self.stop_detail,
            "stop_tick": self.stop_tick,
            "fault": reason in FAULT_STOPS,
            "seconds": round(seconds, 4),
            "tick_ms": {"mean": round(float(np.mean(work)), 4) if work else None,
                        "p50": _pctl(work, 50), "p99": _pctl(work, 99), "max": max(work) if work else None},
            "tick_parts_ms": parts,
            "nonfinite": {"nominal": st.nonfinite_nominal, "native": st.nonfinite_residual},
            "evaluator_errors": st.evaluator_errors,
            "safety": dict(self.safety.counts),
            "shutdown": dict(self.shutdown),
        }
