"""Real-Time Chunking (Black et al. 2025) as LeRobot 0.6 implements it (`lerobot.policies.rtc`), as a
planning strategy.

Under an inference delay d, the query for the chunk that starts at tick t sees the observation of
t - d; the previous chunk's actions from t - d on (`prev_chunk_left_over`) are unexecuted when
the query starts, and the first d of them run while it computes. The new chunk is inpainted
toward that leftover with a soft mask over its rows, 1 on [0, d), falling linearly to 0 over
[d, H), 0 from H on (LeRobot's LINEAR `prefix_attention_schedule`, `execution_horizon` H = 10),
and runs from index d (LeRobot's `ActionQueue.merge` drops the first d rows). The first chunk
of an episode has no leftover and is not guided.

What runs here is RTC's *prefix blending*: new = w * left_over + (1 - w) * new with that mask w,
the target LeRobot's guided inpainting pulls the denoised chunk toward (its guidance weight,
clipped at beta = `max_guidance_weight` = 10, only sets how hard, so blending has no beta). It is the equivalent for a
nominal without a denoising loop (the twin's scripted one, an ACT policy). LeRobot's guided
denoising itself (`predict_action_chunk(..., inference_delay=, prev_chunk_left_over=,
execution_horizon=)` on SmolVLA / pi0 / pi0.5 with `config.rtc_config` set) is not wired in: no
flow policy can be loaded offline here to test it. The strategy names what ran (`describe`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planning import FIRST, SCHEDULE, Plan, SchedulePlanner, advance


@dataclass(frozen=True)
class RTCConfig:
    horizon: int = 10  # LeRobot RTCConfig.execution_horizon


def prefix_weights(delay: int, horizon: int, total: int) -> np.ndarray:
    """LeRobot's LINEAR prefix mask: ones on [0, d), linspace(1, 0) without its ends on [d, H),
    zeros on [H, total); d is clipped to H and the ramp ends at the chunk's end if that comes first."""
    delay = min(delay, horizon)
    end = min(horizon, total)
    ramp = np.linspace(1.0, 0.0, end - delay + 2)[1:-1] if end > delay else np.zeros(0)
    w = np.concatenate([np.ones(delay), ramp, np.zeros(max(total - horizon, 0))])
    return w[:total]


def blend_prefix(new: np.ndarray, left_over: np.ndarray, delay: int, horizon: int) -> np.ndarray:
    """RTC's prefix blending of a fresh chunk toward the previous chunk's leftover (both indexed
    from the query's tick); the horizon is cut to the leftover's length, as LeRobot does."""
    n = min(len(left_over), len(new))
    w = prefix_weights(delay, min(horizon, n), len(new))[:n, None]
    out = np.array(new, dtype=np.float64)
    out[:n] = w * left_over[:n] + (1.0 - w) * out[:n]
    return out


class RTCPlanner(SchedulePlanner):
    name = "rtc"

    def __init__(self, nominal, replan_every: int, delay: int, cfg: RTCConfig = RTCConfig()):
        super().__init__(nominal, replan_every, delay)
        if cfg.horizon < 1:
            raise InputError(None, f"--rtc.horizon must be >= 1, got {cfg.horizon}")
        self.cfg = cfg

    def propose(self, obs: RobotObs, chunk: np.ndarray | None, age: int) -> Plan:
        if not self.due(chunk, age):
            return Plan(None)
        if chunk is None:
            return Plan(self.nominal.chunk(obs), FIRST)
        stale = self.line.stale()
        d = self.delay if stale is not None else 0
        source = stale if stale is not None else obs
        new = blend_prefix(self._query(source), chunk[age - d:], d, self.cfg.horizon)
        return Plan(advance(new, d), SCHEDULE)

    def describe(self) -> dict:
        return {**super().describe(), "strategy": self.name, "horizon": self.cfg.horizon,
                "inpainting": "prefix blending (RTC's soft mask; no guided denoising)"}
