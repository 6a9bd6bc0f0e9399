"""What every task environment (the SO-101 twin, LIBERO) shares: a Task (success, relation map,
time limit) over a Physics with exact snapshots, and the tick counter that goes with them."""

from __future__ import annotations

import numpy as np

from cerevla_data.sim.physics import Snapshot


class TaskEnv:
    """Mixin: needs `self.task`, `self.physics` (`get_state` / `set_state`) and `self.tick`."""

    def relation(self) -> np.ndarray:
        return self.task.relation(self.physics)

    def is_success(self) -> bool:
        return self.task.is_success(self.physics)

    def time_up(self) -> bool:
        return self.tick >= self.task.time_limit_ticks

    def snapshot(self) -> Snapshot:
        return Snapshot(self.physics.get_state(), self.tick)

    def restore(self, snap: Snapshot) -> None:
        self.physics.set_state(snap.physics)
        self.tick = snap.tick
