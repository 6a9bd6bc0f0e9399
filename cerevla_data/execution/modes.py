"""Execution modes by name (paper, "Experimental Setup"; Table I rows), one registry for
collection, evaluation and deployment.

A mode says what the tick step executes: the nominal action (`base`; `frequent` replans every
tick), the native FRR action (`frr` with alpha fixed to 1, `frr_mod` with the learned alpha), or
the governed action (`cerevla`). `expert` runs the privileged expert as the nominal policy: a
reference row, never a result.
"""

from __future__ import annotations

from dataclasses import dataclass

from cerevla_data.errors import InputError


@dataclass(frozen=True)
class ExecutionMode:
    name: str
    title: str  # the row name in the paper's tables
    residual: bool = False  # FRR proposes a native action a_S
    alpha: float | None = None  # a fixed alpha (frr: 1); None: the residual's own
    governed: bool = False  # execute the governor's a_G (eq:governed_action)
    shadow: bool = False  # run the consequence layer without applying it (its vetoes are logged)
    replan_every: int | None = None  # overrides R (frequent: 1)
    policy: str | None = None  # overrides the nominal policy (expert)
    privileged: bool = False  # reads simulator truth: a reference, not a method

    @property
    def evaluated(self) -> bool:
        """Whether the consequence layer (H1, H5, governor) runs in this mode."""
        return self.governed or self.shadow


MODES: dict[str, ExecutionMode] = {m.name: m for m in (
    ExecutionMode("base", "Base"),
    ExecutionMode("frequent", "Frequent replanning", replan_every=1),
    ExecutionMode("frr", "FRR", residual=True, alpha=1.0),
    ExecutionMode("frr_mod", "FRR (modulation variant)", residual=True, shadow=True),
    ExecutionMode("cerevla", "CereVLA", residual=True, governed=True),
    ExecutionMode("expert", "Expert (privileged reference)", policy="expert", replan_every=1, privileged=True),
)}

# Modes `collect` records source trajectories under (a governed run is an evaluation).
SOURCE_MODES = tuple(name for name, m in MODES.items() if not m.governed)


def get_mode(name: str) -> ExecutionMode:
    try:
        return MODES[name]
    except KeyError:
        raise InputError(None, f"unknown mode {name!r}; known: {', '.join(MODES)}") from None
