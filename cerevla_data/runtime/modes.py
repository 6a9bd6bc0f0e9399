"""Execution modes by name (paper, "Experimental Setup"; Table I and Table II rows), one registry
for collection, evaluation and deployment.

A mode says what the tick step executes: the nominal action (`base`; `frequent` replans every
tick), the native FRR action (`frr` with alpha fixed to 1, `frr_mod` with the learned alpha), or
the governed action (`cerevla`, and its Table II ablations `h1_only`, `h5_only`, `h1_h5`, which
apply a subset of the terms of eq:veto: `gates`). `expert` runs the privileged expert as the
nominal policy: a reference row, never a result.

The comparison rows of Table I change *when the nominal is queried and on what*, through a
planning strategy (`planning`, see `cerevla_data.runtime.planning`): `vla_corrector` (a learned
consequence check that truncates the chunk and replans on a trigger), `future_rtc` (plans at the
handoff from a predicted observation under a simulated inference delay) and `rtc` (real-time
chunking: prefix blending toward the previous chunk under the same delay, over a horizon H of
`--rtc.horizon` ticks, or H = R in `rtc_handoff`). A delay can be given
per row as `NAME@D` (`future_rtc@4`: D ticks); `base@D` is the uncompensated delayed base.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from cerevla_data.errors import InputError

# The terms of eq:veto, v = d * [q1 < tau1] * [qK < tauK] * [||dr_CF|| >= delta]; d always applies.
H1, H5, CF = "h1", "h5", "cf"
GATES = (H1, H5, CF)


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
    gates: tuple[str, ...] = GATES  # the eq:veto terms a governed mode applies (Table II ablations)
    planning: str = "schedule"  # when the nominal is queried and on what (cerevla_data.runtime.planning)
    delayable: bool = False  # takes a simulated inference delay (`NAME@D`)
    delay: int | None = None  # ticks; None: the planning config's default (0 for base)
    oracle: bool = False  # reads a fresh measurement a delayed robot would not have: a ceiling, not a method
    params: Any = None  # the planning parameters (`PlanningConfig`), set by `configured`

    @property
    def evaluated(self) -> bool:
        """Whether the consequence layer (H1, H5, governor) runs in this mode."""
        return self.governed or self.shadow

    def configured(self, params) -> "ExecutionMode":
        """This mode with its planning parameters (a `PlanningConfig`); the default delay of the
        delayed peers comes from there unless the name gave one."""
        delay = self.delay
        if delay is None and self.delayable and self.planning != "schedule":
            delay = params.delay
        return replace(self, params=params, delay=delay)


MODES: dict[str, ExecutionMode] = {m.name: m for m in (
    ExecutionMode("base", "Base", delayable=True),
    ExecutionMode("frequent", "Frequent replanning", replan_every=1),
    # the nominal's schedule at VLA-Corrector's own open loop (n_action_steps = 10 = its k)
    ExecutionMode("base_r10", "Base (R = 10)", replan_every=10),
    ExecutionMode("frr", "FRR", residual=True, alpha=1.0),
    ExecutionMode("frr_mod", "FRR (modulation variant)", residual=True, shadow=True),
    ExecutionMode("vla_corrector", "VLA-Corrector", planning="vla_corrector"),
    ExecutionMode("vla_corrector_ogg", "VLA-Corrector (OGG)", planning="vla_corrector_ogg"),
    ExecutionMode("vla_corrector_r10", "VLA-Corrector (R = 10, the original's open loop)", planning="vla_corrector",
                  replan_every=10),
    ExecutionMode("future_rtc", "FutureRTC", planning="future_rtc", delayable=True),
    ExecutionMode("future_rtc_oracle", "FutureRTC (oracle object, ceiling)", planning="future_rtc",
                  delayable=True, oracle=True),
    ExecutionMode("rtc", "RTC prefix blending", planning="rtc", delayable=True),
    # the horizon LeRobot's examples run at (about one chunk per handoff): the ramp ends at the handoff
    ExecutionMode("rtc_handoff", "RTC prefix blending (H = R)", planning="rtc_handoff", delayable=True),
    ExecutionMode("h1_only", "H1 only", residual=True, governed=True, gates=(H1, CF)),
    ExecutionMode("h5_only", "H5 only", residual=True, governed=True, gates=(H5,)),
    ExecutionMode("h1_h5", "H1 + H5", residual=True, governed=True, gates=(H1, H5)),
    ExecutionMode("cerevla", "CereVLA", residual=True, governed=True),
    ExecutionMode("expert", "Expert (privileged reference)", policy="expert", replan_every=1, privileged=True),
)}

# Modes `collect` records source trajectories under (a governed run or a peer's is an evaluation).
SOURCE_MODES = tuple(name for name, m in MODES.items() if not m.governed and m.planning == "schedule")
# Governed modes are collected too (with an H5): the next round of labels comes from the governed policy.
GOVERNED_MODES = tuple(name for name, m in MODES.items() if m.governed)
COLLECT_MODES = SOURCE_MODES + GOVERNED_MODES


def get_mode(name: str | ExecutionMode) -> ExecutionMode:
    """A registered mode by name, or `NAME@D` for a delayable mode run at a delay of D ticks
    (`future_rtc@4`, `base@2`). A mode object is returned as it is."""
    if isinstance(name, ExecutionMode):
        return name
    base, at, delay = name.partition("@")
    try:
        mode = MODES[base]
    except KeyError:
        raise InputError(None, f"unknown mode {name!r}; known: {', '.join(MODES)}") from None
    if not at:
        return mode
    if not mode.delayable:
        delayable = ", ".join(n for n, m in MODES.items() if m.delayable)
        raise InputError(None, f"mode {base!r} takes no delay ({name!r}); delayable: {delayable}")
    if not delay.isdigit():
        raise InputError(None, f"mode {name!r}: the delay after '@' must be a whole number of ticks")
    d = int(delay)
    note = ", uncompensated" if mode.planning == "schedule" else ""
    return replace(mode, name=f"{base}@{d}", title=f"{mode.title} (d = {d}{note})", delay=d)
