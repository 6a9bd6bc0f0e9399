"""The one tick step of every execution mode, on the twin and on the arm:

    observation -> nominal chunk (the mode's planning strategy: every R ticks, or on a trigger,
    or from a delayed / predicted observation) -> native a_S = a_N + alpha * delta (FRR)
    -> evidence (H1, H5) -> governor (eq:veto, eq:governed_action) -> safety layer

`TickStep.propose` makes the model calls (the deploy loop runs it under a deadline on a worker
thread); `TickStep.decide` turns them into the command to send; `TickStep.executed` tells the
evaluator what was sent, so a recurrent H1 belief advances on executed actions. Collection and
evaluation (`cerevla_data.rollout.runner.Runner`) and the deploy loop (`cerevla_deploy.control.loop`) call
exactly these three, so the same seed and mode execute the same actions everywhere.

Every command is rounded to float32, the dtype LeRobot records actions in, so replaying a
recorded table reproduces the run bit for bit. Non-finite model output never executes: a
non-finite native action executes the nominal one (the evaluator sees it as NaN), a non-finite
nominal holds the present position with no residual on top.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np

from cerevla_data.runtime.modes import ExecutionMode
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planners import make_planner
from cerevla_data.runtime.planning import TRIGGER, Plan
from cerevla_data.runtime.safety import SafetyLayer, SafetyResult
from cerevla_data.sim.policies.base import REPLAN_EVERY


def as_recorded(action: np.ndarray) -> np.ndarray:
    """Round to float32 and back: what LeRobot stores, so a recorded run replays bit for bit."""
    return np.asarray(action, dtype=np.float32).astype(np.float64)


def shifted_plan(chunk: np.ndarray, age: int) -> np.ndarray:
    """The nominal plan as seen at this tick: chunk[age:], zero-padded to the chunk length
    (FRR's context, eq:frr_context)."""
    out = np.zeros_like(chunk)
    out[: len(chunk) - age] = chunk[age:]
    return out


@dataclass(frozen=True, slots=True)
class TickInput:
    """The consequence layer's input for one tick (see `cerevla_models.consequence.evaluator`)."""

    frame_index: int  # ticks since the episode start
    state: np.ndarray  # (6,) follower units, before this tick's action
    action_nominal: np.ndarray  # (6,) a_N
    action_native: np.ndarray  # (6,) a_S (NaN where FRR gave a non-finite output)
    alpha: float
    plan_age: int  # ticks since the nominal chunk was planned
    eef_pos: np.ndarray | None = None  # (3,) m; None without forward kinematics
    env_state: np.ndarray | None = None  # (6,) perceived object xyz, goal xyz; None without perception
    stage: int | None = None  # index into cerevla_data.tables.STAGES
    extra: Mapping[str, Any] = field(default_factory=dict)  # further frames columns an H1 provider reads


class ChunkSource(Protocol):
    """The frozen nominal policy: a chunk of goal positions (T, 6), the first one for this tick."""

    name: str

    def reset(self, seed: int) -> None: ...

    def chunk(self, obs: RobotObs) -> np.ndarray: ...

    # optional: `observe(obs)` every tick (a stand-in that counts its staleness in ticks has it)


class ResidualSource(Protocol):
    """FRR or a stand-in: the correction delta (6,) of this tick's nominal action, and alpha."""

    name: str

    def reset(self, seed: int) -> None: ...

    def propose(self, obs: RobotObs, chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]: ...


class Evaluator(Protocol):
    """The consequence layer (`cerevla_models.consequence.evaluator.GovernedEvaluator`)."""

    def reset(self) -> None: ...

    def step(self, tick: TickInput) -> Any: ...  # a decision with veto, action, q1, qK, cf_norm, reason

    def record_executed(self, action: np.ndarray) -> None: ...


@dataclass
class Proposal:
    """The model calls of one tick."""

    chunk: np.ndarray  # the nominal chunk in use (new when `replanned`)
    replanned: bool
    delta: Any  # the residual's raw output (None without a residual)
    alpha: Any
    chunk_ms: float
    residual_ms: float
    plan: Plan | None = None  # the planning strategy's outcome (installed by `decide`)


@dataclass
class Tick:
    """What one tick decided."""

    index: int
    plan_age: int
    replanned: bool
    a_nom: np.ndarray
    a_nat: np.ndarray  # the native action as the evaluator saw it (NaN when non-finite)
    a_gov: np.ndarray  # the governed choice before the safety layer
    action: np.ndarray  # what to send
    alpha: float
    veto: bool
    reason: str
    decision: Any  # the evaluator's decision, None when it did not run or failed
    safety: SafetyResult
    timings: dict[str, float]
    plan_reason: str | None = None  # why a chunk was planned this tick (schedule, first, trigger)

    @property
    def a_native_executable(self) -> np.ndarray:
        """The native action a mode without a governor executes (nominal where a_S is non-finite)."""
        return self.a_nat if np.all(np.isfinite(self.a_nat)) else self.a_nom


def _native(a_nom: np.ndarray, delta: Any, alpha: Any, safety: SafetyLayer) -> tuple[np.ndarray, float] | None:
    """(a_S clipped to the joint limits, alpha), or None for a non-finite or malformed output."""
    try:
        delta = np.asarray(delta, dtype=np.float64)
        alpha = float(alpha)
    except (TypeError, ValueError):
        return None
    if delta.shape != a_nom.shape or not math.isfinite(alpha) or not np.all(np.isfinite(delta)):
        return None
    return as_recorded(np.clip(a_nom + alpha * delta, safety.low, safety.high)), alpha


class TickStep:
    """One mode's decision, tick after tick. Build one per run; `reset(seed)` per episode."""

    def __init__(self, mode: ExecutionMode, nominal: ChunkSource, residual: ResidualSource | None = None,
                 evaluator: Evaluator | None = None, safety: SafetyLayer | None = None, replan_every: int = REPLAN_EVERY):
        if mode.residual and residual is None:
            raise ValueError(f"mode {mode.name!r} needs a residual source")
        if mode.governed and evaluator is None:
            raise ValueError(f"mode {mode.name!r} needs an evaluator (an H5 artifact)")
        self.mode, self.nominal, self.safety = mode, nominal, safety or SafetyLayer.default()
        self.residual = residual if mode.residual else None
        self.evaluator = evaluator if mode.evaluated else None
        self.replan_every = mode.replan_every or replan_every
        self.planner = make_planner(mode, nominal, self.replan_every)
        # a nominal that counts its perception's staleness in ticks sees every observation
        self._observe = getattr(nominal, "observe", None)
        self.counts: dict[str, int] = {}
        self.first_evaluator_error: str | None = None
        self.reset(0)

    def reset(self, seed: int) -> None:
        for part in (self.nominal, self.residual, self.planner):
            if part is not None:
                part.reset(seed)
        if self.evaluator is not None:
            self.evaluator.reset()
        self.chunk: np.ndarray | None = None
        self.age = 0
        self.counts = dict.fromkeys(("replans", "vetoes", "shadow_vetoes", "nonfinite_nominal", "nonfinite_native",
                                     "evaluator_errors", "triggers"), 0)
        self.first_evaluator_error = None
        self.safety.counts = dict.fromkeys(self.safety.counts, 0)
        self._scored = False

    # -------------------------------------------------------------------------------- models
    def propose(self, obs: RobotObs) -> Proposal:
        """The nominal chunk when the planning strategy asks for one, then the residual's
        proposal. Changes no state (the strategy's outcome is installed by `decide`)."""
        t0 = time.perf_counter()
        plan = self.planner.propose(obs, self.chunk, self.age)
        replanned = plan.chunk is not None
        chunk, age = self.chunk, self.age
        if replanned:
            chunk, age = np.asarray(plan.chunk, dtype=np.float64), 0
            if chunk.ndim != 2 or chunk.shape[1] != self.safety.dim or len(chunk) == 0:
                raise ValueError(f"nominal chunk must have shape (T, {self.safety.dim}), got {chunk.shape}")
        t1 = time.perf_counter()
        delta, alpha = (None, 0.0) if self.residual is None else self.residual.propose(obs, chunk, age)
        t2 = time.perf_counter()
        return Proposal(chunk, replanned, delta, alpha, (t1 - t0) * 1e3, (t2 - t1) * 1e3, plan)

    # ------------------------------------------------------------------------------ decision
    def decide(self, index: int, obs: RobotObs, p: Proposal, extra: Mapping[str, Any] | None = None) -> Tick:
        """The command of this tick from its proposal; advances the plan age."""
        t0 = time.perf_counter()
        if p.replanned:
            self.chunk, self.age = p.chunk, 0
            self.counts["replans"] += 1
        plan_reason = None
        if self._observe is not None:
            self._observe(obs)
        if p.plan is not None:
            self.planner.commit(p.plan, obs)
            plan_reason = p.plan.reason
            self.counts["triggers"] += plan_reason == TRIGGER
        age = self.age
        present = np.asarray(obs.state, dtype=np.float64)
        a_nom, a_nat, alpha = self._nominal_and_native(present, p, age)
        t1 = time.perf_counter()
        decision = self._evidence(index, obs, a_nom, a_nat, alpha, age, extra)
        t2 = time.perf_counter()
        veto, a_gov, reason = self._govern(decision, a_nom, a_nat)
        res = self.safety.filter(a_gov, a_nom, present)
        t3 = time.perf_counter()
        self.age += 1
        timings = {"chunk_ms": p.chunk_ms, "residual_ms": p.residual_ms, "native_ms": (t1 - t0) * 1e3,
                   "evaluator_ms": (t2 - t1) * 1e3, "governor_safety_ms": (t3 - t2) * 1e3}
        return Tick(index, age, p.replanned, a_nom, a_nat, a_gov, as_recorded(res.action), alpha, veto, reason,
                    decision, res, timings, plan_reason)

    def executed(self, action: np.ndarray) -> None:
        """The action actually sent this tick (the evaluator's recurrent H1 belief and the
        planning strategy's history advance on it)."""
        self.planner.executed(action)
        if self.evaluator is not None and self._scored:
            self.evaluator.record_executed(action)

    # ------------------------------------------------------------------------------- steps
    def _nominal_and_native(self, present: np.ndarray, p: Proposal, age: int) -> tuple[np.ndarray, np.ndarray, float]:
        a_nom = as_recorded(self.chunk[age])
        if a_nom.shape != (self.safety.dim,) or not np.all(np.isfinite(a_nom)):
            self.counts["nonfinite_nominal"] += 1
            return self.safety.hold(present), self.safety.hold(present), 0.0
        if self.residual is None:
            return a_nom, a_nom, 0.0
        alpha = p.alpha if self.mode.alpha is None else self.mode.alpha
        native = _native(a_nom, p.delta, alpha, self.safety)
        if native is None:
            self.counts["nonfinite_native"] += 1
            return a_nom, np.full_like(a_nom, np.nan), 0.0
        return a_nom, native[0], native[1]

    def _evidence(self, index: int, obs: RobotObs, a_nom, a_nat, alpha: float, age: int, extra) -> Any:
        self._scored = False
        if self.evaluator is None:
            return None
        if obs.perception is not None:
            extra = {"perception": obs.perception, **(extra or {})}
        tick = TickInput(index, np.asarray(obs.state, dtype=np.float64), a_nom, a_nat, alpha, age,
                         obs.eef_pos, obs.env_state, obs.stage, extra or {})
        try:
            decision = self.evaluator.step(tick)
        except Exception as err:  # noqa: BLE001 - fail closed: the governor may only withhold the residual
            self.counts["evaluator_errors"] += 1
            if self.first_evaluator_error is None:
                self.first_evaluator_error = " ".join(f"{type(err).__name__}: {err}".split())
            return None
        self._scored = True
        return decision

    def _govern(self, decision: Any, a_nom: np.ndarray, a_nat: np.ndarray) -> tuple[bool, np.ndarray, str]:
        executable = a_nat if np.all(np.isfinite(a_nat)) else a_nom
        if not self.mode.governed:
            if decision is None:
                return False, executable, self.mode.name
            self.counts["shadow_vetoes"] += bool(decision.veto)
            return False, executable, f"shadow_{decision.reason}"
        if decision is None:
            self.counts["vetoes"] += 1
            return True, a_nom, "evaluator_error"
        self.counts["vetoes"] += bool(decision.veto)
        return bool(decision.veto), as_recorded(decision.action), decision.reason
