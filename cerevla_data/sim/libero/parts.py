"""A LIBERO env's parts: the chunked expert, the nominal stand-in, the robot's view and the safety
layer of LIBERO's OSC delta actions."""

from __future__ import annotations

import numpy as np

from cerevla_data.runtime.safety import SafetyLayer
from cerevla_data.sim.libero.env import LiberoEnv
from cerevla_data.sim.libero.physics import ACTION_DIM
from cerevla_data.sim.libero.policies import LiberoExpert, LiberoNominal
from cerevla_data.sim.libero.view import LiberoView
from cerevla_data.sim.parts import EnvParts


def libero_parts(env: LiberoEnv) -> EnvParts:
    low = np.full(ACTION_DIM, env.action_low)
    return EnvParts(LiberoExpert(env), LiberoNominal(env), LiberoView(env), SafetyLayer.for_deltas(low, -low))
