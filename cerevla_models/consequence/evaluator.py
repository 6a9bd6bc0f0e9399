"""The per-tick consequence layer: H1 + online features + H5 -> Governor (eq:veto, eq:governed_action).

Robot-agnostic: a deploy loop (real SO-101 or the twin) builds a `TickInput` each tick, calls
`step()` before sending the action, sends `decision.action`, then calls `record_executed()`.

    ev = GovernedEvaluator.load("h5.json", h1="geometric", config=GovernorConfig(...))
    ev.warm_up()                                 # once, before the first control tick
    ev.reset()                                   # every episode
    d = ev.step(TickInput(frame_index=t, state=q, action_nominal=a_n, action_native=a_s,
                          alpha=alpha, plan_age=age, eef_pos=p, env_state=env, stage=s))
    robot.send(d.action); ev.record_executed(d.action)

Inputs are rounded to float32 first, the dtype episodes are recorded in, so the features equal
what the labeller computes from the recorded episode (the features H5 was fitted on).

Missing evidence. Without `eef_pos`, `env_state` or `stage` (a real arm without object
perception) there is no relation r_t: q1, ||dr_CF||, the distance/stage features and hence the
H5 margin are NaN. The Governor reads non-finite evidence as the worst case for the residual, so
with any finite tau1, tauK, delta EVERY tick with a nontrivial correction is vetoed (reason
`veto_nonfinite_evidence`) and the arm executes the nominal action: governed execution degrades
to nominal execution, never to an unscored residual (only tau = -inf, "never veto", keeps it).
A non-finite native action is never executed (reason `native_nonfinite`); the features then
read the nominal action in its place, as the rollout records it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from cerevla_data.labels.features import TIME_LIMIT_TICKS
from cerevla_data.labels.h1 import H1Provider, make_h1, relations
from cerevla_data.runtime.modes import GATES, MODES
from cerevla_data.runtime.tick import TickInput
from cerevla_data.sim.backends import delta_actions
from cerevla_data.sim.tasks.base import utility
from cerevla_data.tables import STAGES
from cerevla_models.consequence.governor import Governor, GovernorConfig
from cerevla_models.consequence.online_features import OnlineFeatures
from cerevla_models.consequence.thresholds import read_thresholds
from cerevla_models.h5.artifact import H5Scorer
from cerevla_models.h5.contract import check
from cerevla_models.perception import PERCEPTION_COLUMN, PERCEPTION_DIM

_NO_CF = np.array([math.nan])  # dr_CF without evidence: the Governor reads its norm as +inf


class Timings(NamedTuple):
    """Milliseconds spent in each part of `step` (total includes the input handling)."""

    h1_ms: float
    features_ms: float
    h5_ms: float
    governor_ms: float
    total_ms: float


class GovernedDecision(NamedTuple):
    veto: bool
    action: np.ndarray  # a_G: the (float32-rounded) a_N if vetoed, else a_S
    q1: float  # H1 score (NaN without evidence)
    qK: float  # H5 margin (NaN if any feature is)
    cf_norm: float  # ||dr_CF||_2 (NaN without evidence)
    reason: str  # a cerevla_models.consequence.governor reason constant
    features: np.ndarray  # xi_t (21,), NaN where the batch table would hold null
    timings: Timings


def _recorded(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float32).astype(np.float64)


class GovernedEvaluator:
    """One per control loop; holds the rolling feature history and the H1 provider's belief."""

    def __init__(self, h5: H5Scorer, h1: H1Provider, config: GovernorConfig = GovernorConfig(),
                 time_limit: int = TIME_LIMIT_TICKS, delta_actions: bool = False, gates=GATES):
        self.h5, self.h1, self.config = h5, h1, config
        self.h1_spec = h1.name  # the spec it was made from, when `load` made it
        self.governor = Governor(config, gates)  # gates: the eq:veto terms of the mode (Table II)
        self.features = OnlineFeatures(time_limit, delta_actions)

    @classmethod
    def load(cls, h5_path: str | Path, h1: str | H1Provider | None = None, config: GovernorConfig = GovernorConfig(),
             time_limit: int | None = None, perception: str | None = None, task: str | None = None,
             gates=GATES) -> GovernedEvaluator:
        """From an `h5.json` (raises InputError naming the file) and an H1 spec or provider.

        The artifact's feature contract (`cerevla_models.h5.contract`) fills what is not given (the
        H1 provider, the time limit) and refuses a run whose features would be made differently
        (another H1 spec, time limit or perception source). `task` picks its backend's geometric H1
        and action space (LIBERO's OSC deltas)."""
        h5 = H5Scorer.load(h5_path)
        spec = h1 if isinstance(h1, str) or h1 is None else None
        run = check(h5.meta.get("contract"), h5_path, h1=spec, time_limit=time_limit, perception=perception)
        if spec is None and h1 is not None:
            provider = h1
        else:
            spec = run["h1"] or "geometric"
            provider = make_h1(spec, task)

        evaluator = cls(h5, provider, config, run["time_limit"] or TIME_LIMIT_TICKS,
                        task is not None and delta_actions(task), gates)
        evaluator.h1_spec = spec or provider.name
        return evaluator

    def reset(self) -> None:
        self.features.reset()
        self.h1.reset()

    def warm_up(self, tick: TickInput | None = None) -> None:
        """Step one tick, then reset. The first step builds lazy state (the geometric H1's
        kinematics model: ~100 ms) that would otherwise land on the first real control tick.
        Pass a representative tick for a provider that reads other `extra` columns; the default
        carries a zero perception vector (an RSSM with visual context reads it)."""
        z = np.zeros(6)
        self.step(tick or TickInput(frame_index=0, state=z, action_nominal=z, action_native=z + 1.0, alpha=1.0,
                                    plan_age=0, eef_pos=z[:3], env_state=z, stage=0,
                                    extra={PERCEPTION_COLUMN: np.zeros(PERCEPTION_DIM, dtype=np.float32)}))
        self.reset()

    def step(self, tick: TickInput) -> GovernedDecision:
        t0 = time.perf_counter()
        state, a_n, a_s = _recorded(tick.state), _recorded(tick.action_nominal), _recorded(tick.action_native)
        alpha = float(np.float32(tick.alpha))
        eef = None if tick.eef_pos is None else _recorded(tick.eef_pos)
        env = None if tick.env_state is None else _recorded(tick.env_state)
        stage = None if tick.stage is None else int(tick.stage)
        proposal = a_s if np.isfinite(a_s).all() else a_n  # what the features (and the recording) see

        t1 = time.perf_counter()
        q1, cf = math.nan, _NO_CF
        if eef is not None and env is not None and stage is not None and 0 <= stage < len(STAGES):
            row = {**tick.extra, "frame_index": tick.frame_index, "state": state, "action_nominal": a_n,
                   "action_native": proposal, "alpha": alpha, "plan_age": tick.plan_age, "stage": stage,
                   "eef_pos": eef, "env_state": env}
            d_n, d_s = self.h1.relation_change_tick(row)
            r = relations(eef, env, tick.extra.get("closure_error"))
            q1, cf = float(utility(r + d_s, stage) - utility(r + d_n, stage)), d_s - d_n  # eq:h1_score
        cf_norm = math.sqrt(float(cf @ cf))
        t2 = time.perf_counter()
        xi = self.features.push(tick.frame_index, state, a_n, proposal, alpha, eef, env, stage, q1, cf_norm,
                                float(tick.extra.get("closure_error", 0.0)))
        t3 = time.perf_counter()
        qK = self.h5.score(xi)
        t4 = time.perf_counter()
        decision = self.governor.decide(a_n, a_s, q1, qK, cf)
        t5 = time.perf_counter()
        ms = 1e3
        timings = Timings((t2 - t1) * ms, (t3 - t2) * ms, (t4 - t3) * ms, (t5 - t4) * ms, (t5 - t0) * ms)
        return GovernedDecision(decision.veto, decision.action, q1, qK, cf_norm, decision.reason, xi, timings)

    def record_executed(self, a_exec: np.ndarray) -> None:
        """The action actually sent this tick: a recurrent H1 belief advances on it."""
        self.h1.record_executed(_recorded(a_exec))


def for_collection(h5: str, thresholds: str | None, mode: str, perception: str, task: str):
    """(evaluator, description) for `cerevla-data collect --mode cerevla --h5 ...` (the entry point
    `cerevla.evaluators`): a governed collection is the next round of the label loop, so its
    description records the H5 and thresholds that governed it and the round (the H5's + 1)."""
    from dataclasses import asdict


    h5_path = Path(h5) / "h5.json" if Path(h5).is_dir() else Path(h5)
    values = read_thresholds(thresholds).for_mode(mode) if thresholds else {}
    config = GovernorConfig(**values)
    evaluator = GovernedEvaluator.load(h5_path, None, config, perception=perception, task=task,
                                       gates=MODES[mode].gates)
    collected = (evaluator.h5.meta.get("contract") or {}).get("collection") or {}
    return evaluator, {"h5": str(h5_path), "thresholds": None if thresholds is None else str(thresholds),
                       "h1": evaluator.h1_spec, "governor": asdict(config), "round": int(collected.get("round", 0)) + 1}
