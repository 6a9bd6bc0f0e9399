"""VLA-Corrector's learned dynamics model f (`cerevla-models train-dynamics`), found by the spec
`dynamics:DIR` (entry point group `cerevla.planning_models`; importing this package registers
it too)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cerevla_data.runtime.planning import register_model
from cerevla_data.sim.backends import delta_actions_of_robot
from cerevla_models.dynamics.configuration_dynamics import DynamicsConfig
from cerevla_models.dynamics.modeling_dynamics import DynamicsModel, command_increments, cosine_loss
from cerevla_models.small_models import standardize


class DynamicsPredictor:
    """f for `cerevla_data.runtime.vla_corrector.VLACorrectorPlanner`: raw units in and out; the
    action with the command in force before it (f sees their increment)."""

    def __init__(self, model: DynamicsModel, stats: dict[str, np.ndarray], path: str | None = None):
        model.set_stats(stats)
        self.model, self.stats, self.path = model.eval(), model.stats, path
        self.k, self.robot_type = model.cfg.k, model.cfg.robot_type
        self.delta_actions = delta_actions_of_robot(self.robot_type)
        self.scale = stats["dz_scale"]
        self._t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in stats.items()}

    @classmethod
    def load(cls, path: str | Path) -> "DynamicsPredictor":
        model = DynamicsModel.from_pretrained(path)
        return cls(model, model.stats, str(path))

    def save(self, out: Path) -> None:
        self.model.save_pretrained(out)

    def _inputs(self, z: np.ndarray, a: np.ndarray, command: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        s = self._t
        z = standardize(torch.as_tensor(np.asarray(z, dtype=np.float32))[None], s["z_mean"], s["z_std"])
        u = command_increments(a, command, self.delta_actions).astype(np.float32)
        return z, standardize(torch.as_tensor(u)[None], s["u_mean"], s["u_std"])

    def predict(self, z: np.ndarray, a: np.ndarray, command: np.ndarray) -> np.ndarray:
        """dz_hat (7,): the change of z k ticks after executing `a` at z, `command` in force before."""
        with torch.no_grad():
            out = self.model(*self._inputs(z, a, command))[0].double().numpy()
        return out * self.scale

    def guide(self, z: np.ndarray, a: np.ndarray, command: np.ndarray, target: np.ndarray, step: float) -> np.ndarray:
        """One gradient step of size `step` on the standardized increment against
        1 - cos(f(z, a), target) (OGG's `attract_delta_z_correction` objective); returns the new
        action in raw units."""
        zt, ut = self._inputs(z, a, command)
        ut = ut.clone().requires_grad_(True)
        goal = torch.as_tensor(np.asarray(target, dtype=np.float64) / self.scale, dtype=torch.float32)[None]
        with torch.enable_grad():
            loss = cosine_loss(self.model(zt, ut), goal)
            (grad,) = torch.autograd.grad(loss, ut)
        # the command stays: the step moves the action by the increment's step in raw units
        return np.asarray(a, dtype=np.float64) - step * grad[0].double().numpy() * self.stats["u_std"]


def from_spec(arg: str) -> DynamicsPredictor:
    """Entry point `dynamics`: `dynamics:DIR`."""
    return DynamicsPredictor.load(arg)


register_model("dynamics", from_spec)

__all__ = ["DynamicsConfig", "DynamicsModel", "DynamicsPredictor", "from_spec"]
