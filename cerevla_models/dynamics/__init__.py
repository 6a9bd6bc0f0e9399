"""VLA-Corrector's learned dynamics model f (`cerevla-models train-dynamics`), found by the spec
`dynamics:DIR` (entry point group `cerevla.planning_models`; importing this package registers
it too)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cerevla_data.runtime.planning import register_model
from cerevla_models.dynamics.configuration_dynamics import DynamicsConfig
from cerevla_models.dynamics.modeling_dynamics import DynamicsModel, cosine_loss
from cerevla_models.small_models import standardize


class DynamicsPredictor:
    """f for `cerevla_data.runtime.vla_corrector.VLACorrectorPlanner`: raw units in and out."""

    def __init__(self, model: DynamicsModel, stats: dict[str, np.ndarray], path: str | None = None):
        model.set_stats(stats)
        self.model, self.stats, self.path = model.eval(), model.stats, path
        self.k, self.robot_type = model.cfg.k, model.cfg.robot_type
        self.scale = stats["dz_scale"]
        self._t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in stats.items()}

    @classmethod
    def load(cls, path: str | Path) -> "DynamicsPredictor":
        model = DynamicsModel.from_pretrained(path)
        return cls(model, model.stats, str(path))

    def save(self, out: Path) -> None:
        self.model.save_pretrained(out)

    def _inputs(self, z: np.ndarray, a: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        s = self._t
        z = standardize(torch.as_tensor(np.asarray(z, dtype=np.float32))[None], s["z_mean"], s["z_std"])
        return z, standardize(torch.as_tensor(np.asarray(a, dtype=np.float32))[None], s["a_mean"], s["a_std"])

    def predict(self, z: np.ndarray, a: np.ndarray) -> np.ndarray:
        """dz_hat (7,): the change of z k ticks after executing `a` at z."""
        with torch.no_grad():
            out = self.model(*self._inputs(z, a))[0].double().numpy()
        return out * self.scale

    def guide(self, z: np.ndarray, a: np.ndarray, target: np.ndarray, eta: float) -> np.ndarray:
        """One gradient step of size eta on the standardized action against 1 - cos(f(z, a), target)
        (OGG's `attract_delta_z_correction` objective); returns the new action in raw units."""
        zt, at = self._inputs(z, a)
        at = at.clone().requires_grad_(True)
        goal = torch.as_tensor(np.asarray(target, dtype=np.float64) / self.scale, dtype=torch.float32)[None]
        with torch.enable_grad():
            loss = cosine_loss(self.model(zt, at), goal)
            (grad,) = torch.autograd.grad(loss, at)
        # the step moves the action itself (not its clipped standardized copy)
        return np.asarray(a, dtype=np.float64) - eta * grad[0].double().numpy() * self.stats["a_std"]


def from_spec(arg: str) -> DynamicsPredictor:
    """Entry point `dynamics`: `dynamics:DIR`."""
    return DynamicsPredictor.load(arg)


register_model("dynamics", from_spec)

__all__ = ["DynamicsConfig", "DynamicsModel", "DynamicsPredictor", "from_spec"]
