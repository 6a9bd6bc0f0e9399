"""VLA-Corrector (Pan et al. 2026; `ZJU-OmniAI/vla-corrector`) as a planning strategy.

Every tick the robot's low-dimensional consequence state z_t (`consequence_state`) is read and
the learned dynamics model f predicts the change its action will have caused k ticks later,
dz_hat = f(z_t, a_t), due at t + k (k = 10, the model's). When a prediction falls due it is
compared with what happened, E = 1 - cos(dz_hat, z_t - z_{t-k}) (`consequence_error`), and E
feeds the robust threshold state machine of the original (`ErrorDetector`). A trigger drops the
rest of the chunk and replans at once; between triggers the nominal schedule (R) runs.
`vla_corrector_ogg` also guides that one replan (the original's OGG, objective
`attract_delta_z_correction`): see `VLACorrectorPlanner`.

Deviations, on purpose: z is the twin's low-dimensional observation instead of SigLIP tokens (the
scripted nominal has no vision encoder); the cosine is taken on changes scaled by the model's
per-dimension spread, so metres and gripper units weigh alike; an observed change too small to
have a direction counts as E = 1 where the original adds unseeded 1e-4 noise (in its
high-dimensional token space that gives E ~ 1 too), which keeps runs deterministic. A
non-finite z (object unseen) gives a non-finite E, which the state machine skips, as the
original's does.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planning import FIRST, SCHEDULE, TRIGGER, Plan, SchedulePlanner

Z_DIM = 7  # grasp point (3, m), gripper (follower units), perceived object (3, m)
MIN_CHANGE = 1e-4  # a scaled observed change shorter than this has no direction


def consequence_states(eef_pos: np.ndarray, state: np.ndarray, env_state: np.ndarray) -> np.ndarray:
    """z for a batch of ticks: (N, 3) grasp point, (N, 6) joints (the gripper is the last),
    (N, >= 3) perceived object first -> (N, 7)."""
    return np.concatenate([eef_pos[:, :3], state[:, -1:], env_state[:, :3]], axis=1).astype(np.float64)


def consequence_state(obs: RobotObs) -> np.ndarray:
    """z of one observation; NaN where the robot has no forward kinematics or sees no object."""
    nan3 = np.full((1, 3), np.nan)
    eef = nan3 if obs.eef_pos is None else np.asarray(obs.eef_pos, dtype=np.float64)[None]
    env = nan3 if obs.env_state is None else np.asarray(obs.env_state, dtype=np.float64)[None]
    return consequence_states(eef, np.asarray(obs.state, dtype=np.float64)[None], env)[0]


def consequence_error(predicted: np.ndarray, observed: np.ndarray, scale: np.ndarray) -> float:
    """E = 1 - cos(dz_hat, dz) on changes divided by `scale`; NaN when either is non-finite."""
    p, o = np.asarray(predicted) / scale, np.asarray(observed) / scale
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(o))):
        return math.nan
    no, np_ = float(np.linalg.norm(o)), float(np.linalg.norm(p))
    if no < MIN_CHANGE or np_ == 0.0:
        return 1.0
    return 1.0 - float(p @ o) / (no * np_)


@dataclass(frozen=True)
class DetectorConfig:
    """The original's `RobustThresholdState` parameters, its defaults (`cooldown_steps` from its
    published evaluation command, `--meltdown_cooldown_steps=10`; the dataclass default is 0)."""

    window_size: int = 15  # clean E-bar values the robust threshold looks at
    base_noise_floor: float = 0.25  # T_on, T_off never drop below this
    bootstrap_initial_threshold: float = 10.0  # the threshold reported during warm-up
    bootstrap_queue_size: int = 15  # warm-up: E-bar values before the first threshold (no trigger)
    ewma_alpha: float = 0.35  # E-bar = alpha * E + (1 - alpha) * E-bar
    k_on: float = 3.0  # T_on = max(floor, median + k_on * MAD)
    k_off: float = 2.0  # T_off = max(floor, median + k_off * MAD), at most T_on
    trigger_margin: float = 0.02  # "above" means E-bar > T_on + margin
    jump_trigger: float = 0.06  # or a one-tick rise of E-bar above this while E-bar > T_on
    trigger_consecutive_steps: int = 5  # ticks above in a row to fire
    reset_consecutive_steps: int = 5  # ticks below T_off in a row to clear the alert
    cooldown_steps: int = 10  # after a trigger, only the hard rule can fire for this many ticks
    hard_retrigger_margin: float = 0.08  # hard rule: E-bar > T_on + this ...
    hard_retrigger_consecutive_steps: int = 3  # ... for this many ticks in a row


class ErrorDetector:
    """The original's robust EWMA / median + MAD threshold state machine, one E value per call.

    `update(e)` returns whether it fires on this value. Non-finite values change nothing. The
    first `bootstrap_queue_size` E-bar values only seed the threshold. While alerted, the clean
    history takes E-bar clipped to T_on, so an excursion does not raise its own threshold.
    """

    def __init__(self, cfg: DetectorConfig = DetectorConfig()):
        self.cfg = cfg
        self.ebar: float | None = None
        self.warmup: list[float] = []
        self.ready = False
        self.clean: deque[float] = deque(maxlen=max(2, cfg.window_size))
        self.t_on = self.t_off = float(cfg.bootstrap_initial_threshold)
        self.alert = False
        self.over = self.under = self.hard = self.cooldown = 0

    def copy(self) -> "ErrorDetector":
        new = copy.copy(self)
        new.warmup, new.clean = list(self.warmup), deque(self.clean, maxlen=self.clean.maxlen)
        return new

    def _thresholds(self, values) -> tuple[float, float]:
        q = np.asarray(values, dtype=np.float64)
        med = float(np.median(q))
        mad = max(float(np.median(np.abs(q - med))), 1e-6)
        c = self.cfg
        on = max(c.base_noise_floor, med + c.k_on * mad)
        return on, min(on, max(c.base_noise_floor, med + c.k_off * mad))

    def update(self, e: float) -> bool:
        if not math.isfinite(e):
            return False
        c = self.cfg
        prev = self.ebar
        alpha = min(max(c.ewma_alpha, 1e-6), 1.0)
        ebar = e if prev is None else alpha * e + (1.0 - alpha) * prev
        jump = 0.0 if prev is None else abs(ebar - prev)
        self.ebar = ebar
        if not self.ready:
            self.warmup = (self.warmup + [ebar])[-c.bootstrap_queue_size:]
            if len(self.warmup) >= c.bootstrap_queue_size:
                self.t_on, self.t_off = self._thresholds(self.warmup)
                self.clean.extend(self.warmup)
                self.ready = True
            return False
        self.t_on, self.t_off = on, off = self._thresholds(self.clean)
        self.over = self.over + 1 if ebar > on + c.trigger_margin else 0
        self.hard = self.hard + 1 if ebar > on + c.hard_retrigger_margin else 0
        self.under = self.under + 1 if ebar < off else 0
        if self.alert and self.under >= c.reset_consecutive_steps:
            self.alert, self.over, self.hard = False, 0, 0
        if self.cooldown > 0:
            self.cooldown -= 1
            fired = self.hard >= c.hard_retrigger_consecutive_steps
        else:
            fired = (jump > c.jump_trigger and ebar > on) or self.over >= c.trigger_consecutive_steps
        if fired:
            self.alert, self.cooldown = True, max(0, c.cooldown_steps)
            self.over = self.hard = self.under = 0
        self.clean.append(self._history_value(ebar, on))
        return fired

    def _history_value(self, ebar: float, on: float) -> float:
        """What enters the clean history: while alerted, E-bar clipped to T_on."""
        return min(ebar, on) if self.alert else ebar


@dataclass(frozen=True)
class VLACorrectorConfig:
    dynamics: str | None = None  # folder of `cerevla-models train-dynamics` (f and its k)
    guidance_eta: float = 1.0  # OGG step (the original's published evaluation: --guidance_eta=1)
    # The step the original's per-denoising-step guidance sums to, per unit eta.
    guidance_effective: float = 0.55
    detector: DetectorConfig = field(default_factory=DetectorConfig)


class _Memo(NamedTuple):
    z: np.ndarray
    command: np.ndarray  # the command in force at this tick
    pending: list  # [(due tick, dz_hat)]
    detector: ErrorDetector
    error: float


class VLACorrectorPlanner(SchedulePlanner):
    """Detect-and-replan on the nominal schedule. `model` is a dynamics model: `k`, `scale` (7,),
    `predict(z, a, command) -> dz` (`command`: the one in force before `a`), and for the guided
    variant `guide(z, a, command, target, step) -> a`.

    Guided replan (OGG). The original adds a gradient step on the flow velocity at each denoising
    step so that the predicted consequence of the chunk's first action, f(z_t, a_0), points along
    dz_hat - dz (the change that was expected but did not happen). The scripted nominal has no
    denoising loop, so the same objective is applied as one gradient step on the first action of
    the new chunk, in the units the original's velocity lives in: f's action input, the command's
    increment standardized by its spread, with the step the original's steps sum to
    (`guidance_effective` * `guidance_eta`; `model.guide`). The chunk's later rows move with the
    first, the shift fading linearly to none at the chunk's end, as a denoiser that sees the whole
    chunk carries a change of its first row into the rows after it.
    """

    name = "vla_corrector"

    def __init__(self, nominal, replan_every: int, cfg: VLACorrectorConfig, model, guided: bool = False):
        super().__init__(nominal, replan_every)
        self.cfg, self.model, self.guided = cfg, model, guided
        self.k = int(model.k)
        self.reset(0)

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self.t = 0
        self.history: deque[tuple[int, np.ndarray]] = deque(maxlen=self.k + 1)
        self.pending: list[tuple[int, np.ndarray]] = []
        self.last: tuple | None = None  # (z, executed action, command before it) of the last tick
        self.command: np.ndarray | None = None  # the last executed action (None: the present position)
        self.command_now: np.ndarray | None = None
        self.detector = ErrorDetector(self.cfg.detector)
        self.z_now: np.ndarray | None = None
        self.errors: list[float] = []  # E per tick it was due (NaN: not scorable)
        self.triggers = 0

    def _z_at(self, tick: int) -> np.ndarray | None:
        for t, z in self.history:
            if t == tick:
                return z
        return None

    def propose(self, obs: RobotObs, chunk: np.ndarray | None, age: int) -> Plan:
        z = consequence_state(obs)
        pending = list(self.pending)
        if self.last is not None:
            pending.append((self.t - 1 + self.k, np.asarray(self.model.predict(*self.last), dtype=np.float64)))
        detector, fired, error, target = self.detector, False, math.nan, None
        if pending and pending[0][0] == self.t:
            _, predicted = pending.pop(0)
            past = self._z_at(self.t - self.k)
            if past is not None:
                observed = z - past
                error = consequence_error(predicted, observed, self.model.scale)
                detector = detector.copy()
                fired = detector.update(error)
                target = predicted - observed
        command = np.asarray(obs.state, dtype=np.float64) if self.command is None else self.command
        memo = _Memo(z, command, pending, detector, error)
        if not (fired or self.due(chunk, age)):
            return Plan(None, memo=memo)
        new = np.array(self.nominal.chunk(obs), dtype=np.float64)
        if fired and self.guided:
            step = self.cfg.guidance_effective * self.cfg.guidance_eta
            shift = self.model.guide(z, new[0], command, target, step) - new[0]
            new += (1.0 - np.arange(len(new)) / len(new))[:, None] * shift
        reason = TRIGGER if fired else (FIRST if chunk is None else SCHEDULE)
        return Plan(new, reason, memo)

    def commit(self, plan: Plan, obs: RobotObs) -> None:
        m: _Memo = plan.memo
        self.pending, self.detector, self.z_now, self.command_now = m.pending, m.detector, m.z, m.command
        self.history.append((self.t, m.z))
        if not math.isnan(m.error):
            self.errors.append(m.error)
        self.triggers += plan.reason == TRIGGER
        self.t += 1

    def executed(self, action: np.ndarray) -> None:
        action = np.asarray(action, dtype=np.float64).copy()
        self.last, self.command = (self.z_now, action, self.command_now), action

    def describe(self) -> dict:
        return {"strategy": "vla_corrector_ogg" if self.guided else self.name, "replan_every": self.replan_every,
                "k": self.k, "dynamics": getattr(self.model, "path", None),
                "guidance_eta": self.cfg.guidance_eta if self.guided else None,
                "guidance_effective": self.cfg.guidance_effective if self.guided else None,
                "detector": dataclasses.asdict(self.cfg.detector)}
