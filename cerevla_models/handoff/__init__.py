"""FutureRTC's handoff predictor (`cerevla-models train-handoff`), found by the spec `handoff:DIR`
(entry point group `cerevla.planning_models`; importing this package registers it too)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cerevla_data.runtime.future_rtc import apply_residual, handoff_inputs, right_aligned
from cerevla_data.runtime.observation import RobotObs
from cerevla_data.runtime.planning import register_model
from cerevla_data.sim.tasks.base import PLACE
from cerevla_models.handoff.configuration_handoff import HandoffConfig
from cerevla_models.handoff.modeling_handoff import HandoffModel
from cerevla_models.small_models import standardize


class HandoffPredictor:
    """For `cerevla_data.runtime.future_rtc.FutureRTCPlanner`: the observation at the handoff."""

    def __init__(self, model: HandoffModel, stats: dict[str, np.ndarray], path: str | None = None):
        model.set_stats(stats)
        self.model, self.stats, self.path = model.eval(), model.stats, path
        self.cfg = model.cfg
        self.max_delay, self.robot_type = self.cfg.max_delay, self.cfg.robot_type

    @classmethod
    def load(cls, path: str | Path) -> "HandoffPredictor":
        model = HandoffModel.from_pretrained(path)
        return cls(model, model.stats, str(path))

    def save(self, out: Path) -> None:
        self.model.save_pretrained(out)

    def predict(self, stale: RobotObs, committed: np.ndarray, delay: int):
        """(state, grasp point or None, object or None) at the handoff, from the stale
        observation and the d committed actions (d, A)."""
        c, s = self.cfg, self.stats
        state = np.asarray(stale.state, dtype=np.float64)[None]
        buf = right_aligned(np.asarray(committed, dtype=np.float64), c.max_delay, c.action_dim)[None]
        eef = None if stale.eef_pos is None else np.asarray(stale.eef_pos, dtype=np.float64)[None]
        obj = None if stale.env_state is None else np.asarray(stale.env_state, dtype=np.float64)[None, :3]
        place = np.array([stale.stage == PLACE])
        robot, objects, proxy = handoff_inputs(state, buf, np.array([delay]), c.max_delay, eef, obj, place,
                                               c.delta_actions)
        r = torch.as_tensor(standardize(robot, s["robot_mean"], s["robot_std"]), dtype=torch.float32)
        with torch.no_grad():
            out_r = self.model.robot(r)[0].double().numpy()
            out_o = None
            if objects is not None:
                o = torch.as_tensor(standardize(np.nan_to_num(objects), s["object_mean"], s["object_std"]),
                                    dtype=torch.float32)
                out_o = self.model.object(o)[0].double().numpy()
        j = c.state_dim
        out_r = out_r.clip(s["target_low"][:j + 3], s["target_high"][:j + 3])
        out_o = None if out_o is None else out_o.clip(s["target_low"][j + 3:], s["target_high"][j + 3:])
        scale = s["target_scale"]
        state_hat = apply_residual(proxy, (out_r[:j] * scale[:j])[None], c.delta_actions)[0]
        eef_hat = None if eef is None else eef[0] + out_r[j:] * scale[j:j + 3]
        obj_hat = None if out_o is None else obj[0] + out_o * scale[j + 3:]  # NaN stays NaN (unseen)
        return state_hat, eef_hat, obj_hat


def from_spec(arg: str) -> HandoffPredictor:
    """Entry point `handoff`: `handoff:DIR`."""
    return HandoffPredictor.load(arg)


register_model("handoff", from_spec)

__all__ = ["HandoffConfig", "HandoffModel", "HandoffPredictor", "from_spec"]
