"""The trained FRR as a residual source of the tick step (`cerevla_data.runtime.tick.ResidualSource`),
found by the spec `frr:DIR` through the entry-point group `cerevla.residuals`.

FRR reads what the robot has: joints and the grasp point from forward kinematics (and, with a
visual context, the perception features). It never reads the twin's true state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cerevla_data.errors import InputError
from cerevla_data.runtime.observation import RobotObs
from cerevla_models.frr.inference import FRRResidual


class FRRSource:
    name = "frr"
    stand_in = False

    def __init__(self, model: FRRResidual, path: str):
        self.model, self.path = model, path
        self.spec = f"frr:{path}"
        self.robot_type = model.cfg.robot_type  # the frames it learned from (`sources.bind`)

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> "FRRSource":
        """A checkpoint folder of `cerevla-models train-frr`; InputError naming it when it is not one."""
        path = Path(path)
        if not path.is_dir():
            raise InputError(path, "no such FRR checkpoint folder")
        try:
            model = FRRResidual.load(path, variant="frr_mod", device=device)
        except (OSError, RuntimeError, KeyError, ValueError) as err:  # missing files, other architecture
            raise InputError(path, f"not a loadable FRR checkpoint ({type(err).__name__}: "
                                   f"{' '.join(str(err).split())[:200]})") from None
        return cls(model, str(path))

    def select_task(self, instruction: str) -> None:
        try:
            self.model.select_task(instruction)
        except ValueError as err:
            raise InputError(self.path, str(err)) from None

    def describe(self) -> dict:
        return {"source": self.spec, "stand_in": False, "params": self.model.cfg.to_dict()}

    def reset(self, seed: int) -> None:
        self.model.reset(seed)

    def propose(self, obs: RobotObs, chunk: np.ndarray, plan_age: int) -> tuple[np.ndarray, float]:
        """(delta, alpha) for this tick; the mode decides whether alpha is used (frr fixes it to 1)."""
        delta, alpha = self.model.propose(obs, chunk, plan_age)
        return np.asarray(delta, dtype=np.float64), float(alpha)


def from_spec(arg: str, device: str = "cpu") -> FRRSource:
    """Entry point `frr`: `frr:DIR`."""
    if not arg:
        raise InputError(None, "residual 'frr' needs a checkpoint folder: frr:DIR")
    return FRRSource.load(arg, device)
