"""The geometric H1 provider for LIBERO's OSC actions (kinematics only, no learning).

A 7-d OSC action moves the EEF by about `POS_RATE` m per unit per tick (robosuite's OSC in
steady state). In the place and closure stages the object, or the handle, is held and moves with
the EEF; the goal is fixed. The closure error changes by the held point's motion along the
object-goal offset (exact for a drawer's slide, a chord for a knob or a door). Servo lag and
contact are ignored, as in the twin's geometric provider: largely common to both branches,
which is what the paired score compares.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import polars as pl

from cerevla_data.errors import InputError
from cerevla_data.sim.libero.physics import POS_RATE
from cerevla_data.sim.tasks.base import CLOSURE, PLACE, REL_CLOSURE, REL_OBJ_EEF, REL_OBJ_GOAL, RELATION_DIM
from cerevla_data.tables_io import column_matrix


class LiberoGeometricH1:
    name = "geometric"
    requires = ("action_nominal", "action_native", "stage", "env_state")

    def changes(self, a_nom: np.ndarray, a_nat: np.ndarray, stage: np.ndarray, env_state: np.ndarray,
                closure: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        held = np.isin(stage, (PLACE, CLOSURE))[:, None]
        offset = env_state[:, 0:3] - env_state[:, 3:6]
        unit = offset / np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-9)
        closing = (np.asarray(stage) == CLOSURE) & (np.abs(closure) > 0)

        def change(actions: np.ndarray) -> np.ndarray:
            d_eef = POS_RATE * np.clip(actions[:, :3], -1.0, 1.0)
            d_obj = np.where(held, d_eef, 0.0)
            d = np.zeros((len(actions), RELATION_DIM))
            d[:, REL_OBJ_EEF] = d_obj - d_eef
            d[:, REL_OBJ_GOAL] = d_obj
            d[:, REL_CLOSURE] = np.where(closing, np.sign(closure) * np.sum(unit * d_obj, axis=1), 0.0)
            return d

        return change(a_nom), change(a_nat)

    def relation_change(self, frames: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        missing = [c for c in self.requires if c not in frames.columns]
        if missing:
            raise InputError(None, f"H1 provider {self.name!r} (LIBERO) needs frames columns {', '.join(missing)}")
        closure = frames.get_column("closure_error").to_numpy() if "closure_error" in frames.columns else np.zeros(len(frames))
        return self.changes(column_matrix(frames, "action_nominal"), column_matrix(frames, "action_native"),
                            frames.get_column("stage").to_numpy(), column_matrix(frames, "env_state"),
                            np.asarray(closure, dtype=np.float64))

    def reset(self) -> None:
        """Stateless."""

    def relation_change_tick(self, row: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        vec = lambda c: np.asarray(row[c], dtype=np.float64)[None]  # noqa: E731
        d_nom, d_nat = self.changes(vec("action_nominal"), vec("action_native"), np.array([row["stage"]]),
                                    vec("env_state"), np.array([float(row.get("closure_error", 0.0))]))
        return d_nom[0], d_nat[0]

    def record_executed(self, action: np.ndarray) -> None:
        """Stateless."""
