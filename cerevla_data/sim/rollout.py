"""Run twin episodes under an execution mode (DESIGN.md, "Execution modes").

Every tick: the nominal chunk (replanned every R ticks, or every tick in `frequent`), the
expert's chunk from the true state (the FRR training target), the residual proposal, and the
executed action the mode picks. A `TickLog` can record all of it with the exact snapshot taken
before the tick's action.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from cerevla_data.sim.policies import Expert, ScriptedNominal
from cerevla_data.sim.residual import ResidualSource
from cerevla_data.sim.twin import Observation, Twin
from cerevla_data.sim.units import clip_units

MODES = ("expert", "base", "frequent", "frr", "frr_mod")

def as_recorded(action: np.ndarray) -> np.ndarray:
    """Round to float32, the dtype LeRobot stores actions in, so the run executes exactly what is
    recorded and replaying the table reproduces the run bit for bit."""
    return np.asarray(action, dtype=np.float32).astype(np.float64)


def shifted_plan(chunk: np.ndarray, age: int) -> np.ndarray:
    """The nominal plan as seen at this tick: chunk[age:], zero-padded to the chunk length
    (FRR's context, eq:frr_context)."""
    out = np.zeros_like(chunk)
    out[: len(chunk) - age] = chunk[age:]
    return out


@dataclass(frozen=True)
class TickContext:
    """What an executor sees at a tick, before the action is sent."""

    tick: int
    obs: Observation
    action_nominal: np.ndarray
    action_native: np.ndarray
    alpha: float
    plan_age: int


# Chooses the executed action from the tick's context. The governed mode of cerevla_deploy
# plugs in here; the modes above are fixed choices.
Executor = Callable[[TickContext], np.ndarray]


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


class Runner:
    """Owns the twin and the policies; runs one seeded episode per call."""

    def __init__(self, twin: Twin, residual: ResidualSource | None = None, nominal: ScriptedNominal | None = None):
        self.twin = twin
        self.expert = Expert(twin)
        self.nominal = nominal or ScriptedNominal(twin)
        self.residual = residual

    def run(self, seed: int, mode: str, record: bool = False, executor: Executor | None = None) -> EpisodeResult:
        if mode not in MODES and executor is None:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        needs_residual = mode in ("frr", "frr_mod") or executor is not None
        if needs_residual and self.residual is None:
            raise ValueError(f"mode {mode!r} needs a residual source")
        twin = self.twin
        obs = twin.reset(seed)
        self.expert.reset(seed)
        self.nominal.reset(seed)
        if self.residual is not None:
            self.residual.reset(seed)
        replan = 1 if mode == "frequent" else self.nominal.replan_every
        log = TickLog() if record else None
        chunk, age, chunk_id, success = None, replan, -1, False
        while not twin.time_up():
            if age >= replan:
                chunk, age, chunk_id = self.nominal.plan(obs), 0, chunk_id + 1
            a_nom = as_recorded(chunk[age])
            expert_chunk = self.expert.plan(obs)
            if needs_residual:
                delta, alpha = self.residual.propose(obs, chunk, age, expert_chunk)
                alpha = 1.0 if mode == "frr" else float(alpha)
                a_nat = as_recorded(clip_units(a_nom + alpha * delta))
                if not np.all(np.isfinite(a_nat)):
                    a_nat = a_nom  # non-finite native output executes the nominal action
            else:
                a_nat, alpha = a_nom, 0.0
            if executor is not None:
                a_exec = as_recorded(executor(TickContext(twin.tick, obs, a_nom, a_nat, alpha, age)))
            else:
                a_exec = {"expert": as_recorded(expert_chunk[0]), "base": a_nom, "frequent": a_nom}.get(mode, a_nat)
            if log is not None:
                log.add(
                    sim_state=twin.physics.get_state(), state=obs.joints, eef_pos=obs.eef_pos,
                    env_state=obs.env_state, stage=obs.stage, action=a_exec, action_nominal=a_nom,
                    action_native=a_nat, alpha=alpha, plan_age=age, chunk_id=chunk_id,
                    expert_chunk=expert_chunk.reshape(-1), nominal_chunk=shifted_plan(chunk, age).reshape(-1),
                )
            obs = twin.step(a_exec)
            age += 1
            if twin.is_success():
                success = True
                break
        return EpisodeResult(seed, mode, success, twin.tick, log)
