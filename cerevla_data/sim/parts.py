"""The parts an episode needs on an environment: the privileged expert, the nominal stand-in, the
robot's view and the safety layer of its action space (`cerevla_data.sim.backends.parts` picks the env's)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.sim.policies import Expert, ScriptedNominal
from cerevla_data.sim.view import TwinView


@dataclass
class EnvParts:
    expert: Any  # privileged ChunkPolicy (closed loop)
    nominal: Any  # the scripted nominal "VLA" stand-in
    view: Any  # truth Observation -> RobotObs
    safety: Any  # SafetyLayer of the env's action space


def twin_parts(twin) -> EnvParts:
    return EnvParts(Expert(twin), ScriptedNominal(twin), TwinView(), SafetyLayer.default())
