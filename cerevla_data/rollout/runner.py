"""Twin episodes under an execution mode, for collection and evaluation.

Each tick goes through `cerevla_data.runtime.tick.TickStep` (the same step the deploy loop
runs): the nominal chunk (every R ticks, or every tick in `frequent`), the residual proposal, the
evidence and governor when the mode has them, the safety layer. A `TickLog` can record the tick
with the exact snapshot taken before its action and the privileged expert's chunk (the FRR
training target).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cerevla_data.runtime.modes import get_mode
from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.runtime.sources import bind, make_residual
from cerevla_data.runtime.tick import Evaluator, ResidualSource, Tick, TickStep, shifted_plan
from cerevla_data.sim.backends import parts
from cerevla_data.sim.policies import ChunkPolicy
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import ROBOT_TYPE
from cerevla_data.sim.view import TwinView


@dataclass
class TickLog:
    """Per-tick columns of one episode (lists of arrays, stacked by `arrays()`)."""

    columns: dict[str, list] = field(default_factory=dict)

    def add(self, **values) -> None:
        for k, v in values.items():
            self.columns.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.columns.items()}


@dataclass
class EpisodeResult:
    seed: int
    mode: str
    success: bool
    ticks: int
    log: TickLog | None = None
    counts: dict[str, int] = field(default_factory=dict)  # the tick step's counters (vetoes, replans, ...)
    evaluator_ms: list[float] = field(default_factory=list)  # consequence-layer time per scored tick


class Runner:
    """Owns the twin, its view and the policies; runs one seeded episode per call.

    `residual` is a source or a spec (`noisy_expert`, `frr:DIR`); the stand-in shares the
    runner's expert, so a tick's expert chunk is planned once. The `evaluator` governs the
    governed modes, and runs in shadow in `frr_mod` only when `shadow` is set.
    """

    def __init__(self, twin: Twin, residual: ResidualSource | str | None = None, nominal: ChunkPolicy | None = None,
                 evaluator: Evaluator | None = None, safety: SafetyLayer | None = None, view: TwinView | None = None,
                 shadow: bool = False):
        self.twin = twin  # the twin or another backend's env (`cerevla_data.sim.backends`)
        default = parts(twin)
        self.expert = default.expert
        self.nominal = nominal or default.nominal
        self.residual = make_residual(residual, self.expert) if isinstance(residual, str) else residual
        if self.residual is not None:
            bind(self.residual, getattr(twin, "robot_type", ROBOT_TYPE), twin.task.instruction)
        self.evaluator = evaluator
        self.safety = safety or default.safety
        self.view = view or default.view
        self.shadow = shadow

    def step_for(self, mode: str) -> TickStep:
        m = get_mode(mode)
        nominal = self.expert if m.policy == "expert" else self.nominal
        evaluator = self.evaluator if m.governed or self.shadow else None
        return TickStep(m, nominal, self.residual, evaluator, self.safety, self.nominal.replan_every)

    def run(self, seed: int, mode: str, record: bool = False, record_expert: bool = True,
            max_ticks: int | None = None) -> EpisodeResult:
        step = self.step_for(mode)
        twin = self.twin
        truth = twin.reset(seed)
        self.expert.reset(seed)
        self.view.reset(seed)
        step.reset(seed)
        log = TickLog() if record else None
        limit = twin.task.time_limit_ticks if max_ticks is None else min(max_ticks, twin.task.time_limit_ticks)
        result = EpisodeResult(seed, mode, False, 0, log)
        chunk_id = -1
        while twin.tick < limit:
            obs = self.view(truth)
            # The relation's articulated-joint error (0 on the twin), as the frames table records it.
            extra = {"closure_error": float(np.float32(truth.closure_error))}
            tick = step.decide(twin.tick, obs, step.propose(obs), extra)
            chunk_id += tick.replanned
            if log is not None:
                self._record(log, obs, tick, chunk_id, step, record_expert)
            if tick.decision is not None:
                result.evaluator_ms.append(tick.timings["evaluator_ms"])
            truth = twin.step(tick.action)
            step.executed(tick.action)
            if twin.is_success():
                result.success = True
                break
        result.ticks, result.counts = twin.tick, dict(step.counts)
        return result

    def _record(self, log: TickLog, obs, tick: Tick, chunk_id: int, step: TickStep, record_expert: bool) -> None:
        columns = dict(
            sim_state=self.twin.physics.get_state(), state=obs.state, eef_pos=obs.eef_pos, env_state=obs.env_state,
            stage=obs.stage, action=tick.action, action_nominal=tick.a_nom, action_native=tick.a_native_executable,
            alpha=tick.alpha, plan_age=tick.plan_age, chunk_id=chunk_id, veto=tick.veto,
            nominal_chunk=shifted_plan(step.chunk, tick.plan_age).reshape(-1),
        )
        if obs.perception is not None:
            columns["perception"] = obs.perception
        if obs.sim is not None:
            columns["closure_error"] = obs.sim.closure_error
        images = getattr(self.twin, "recorded_images", None)  # a backend that renders cameras
        if images is not None:
            columns.update({f"image.{cam}": img for cam, img in images().items()})
        if record_expert:
            columns["expert_chunk"] = self.expert.chunk(obs).reshape(-1)
        log.add(**columns)
