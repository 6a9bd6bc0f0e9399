"""Residual sources by spec: `noisy_expert` (the twin's named stand-in) or `KIND:ARG` from a
package that declares a factory in the entry-point group `cerevla.residuals` (cerevla_models
declares `frr`, so `frr:DIR` loads a `cerevla-models train-frr` checkpoint without this package
importing cerevla_models); the consequence layer of a governed mode, from the group
`cerevla.evaluators`; and a policy folder as the frozen nominal, from the group `cerevla.nominals`
(cerevla_models declares `lerobot`: any LeRobot policy folder)."""

from __future__ import annotations

import json
from importlib.metadata import entry_points
from pathlib import Path

from cerevla_data.errors import InputError
from cerevla_data.runtime.tick import ResidualSource
from cerevla_data.sim.libero.suites import is_libero_name
from cerevla_data.sim.policies.base import REPLAN_EVERY, ChunkPolicy
from cerevla_data.sim.policies.noisy_expert import NoisyExpertResidual

RESIDUAL_GROUP = "cerevla.residuals"
EVALUATOR_GROUP = "cerevla.evaluators"  # who builds the consequence layer of a governed mode
NOMINAL_GROUP = "cerevla.nominals"  # who loads a policy folder as the nominal
# A LeRobot LIBERO policy's camera features -> LIBERO's cameras (lerobot.envs.libero's names).
POLICY_CAMERAS = {"observation.images.image": "agentview", "observation.images.image2": "eye_in_hand"}
STAND_IN = "noisy_expert"


def make_residual(spec: str, expert=None, **options) -> ResidualSource:
    """A residual source from its spec; the stand-in needs the twin's `Expert`. `options` go to
    the factory of a plugin (e.g. `device=` for FRR)."""
    kind, _, arg = spec.partition(":")
    if kind == STAND_IN:
        if arg or expert is None:
            raise InputError(None, f"residual {spec!r}: the stand-in takes no argument and needs the twin's expert")

        return NoisyExpertResidual(expert)
    factories = [ep for ep in entry_points(group=RESIDUAL_GROUP, name=kind)]
    if not factories:
        raise InputError(None, f"unknown residual {spec!r}; known: {STAND_IN}, frr:DIR")
    try:
        factory = factories[0].load()
    except ImportError as err:  # e.g. frr on a core install without torch
        raise InputError(None, f"residual {spec!r} needs the models extra (pip install -e .[models]): {err}") from None
    return factory(arg, **options)


def bind(source: ResidualSource, robot_type: str, instruction: str) -> None:
    """Fit a learned residual to the robot and task it runs on: refuse one trained on another
    robot's frames (its actions would not fit), and point one trained on several tasks at this
    task's instruction (`select_task`, which refuses a task it never saw)."""
    trained = getattr(source, "robot_type", None)
    if trained is not None and trained != robot_type:
        raise InputError(getattr(source, "path", None), f"the residual was trained on {trained} frames, "
                                                         f"but the robot here is {robot_type}")
    if hasattr(source, "select_task"):
        source.select_task(instruction)


def describe(source: ResidualSource | None) -> dict | None:
    """What a dataset's metadata and a table record about the residual that ran."""
    if source is None:
        return None
    if hasattr(source, "describe"):
        return source.describe()
    return {"source": getattr(source, "spec", source.name), "stand_in": bool(getattr(source, "stand_in", False))}


def governed_evaluator(h5: str, thresholds: str | None, mode: str, perception: str, task: str):
    """(evaluator, description): the consequence layer of a governed mode's episodes (a governed
    collection, a calibration), from the package that declares it (cerevla_data cannot import it)."""
    factory = _plugin(EVALUATOR_GROUP, "h5", None, "a governed mode needs the models and deploy extras "
                                                    "(pip install -e .[deploy])")
    return factory(h5, thresholds, mode, perception, task)


def _plugin(group: str, name: str, where, missing: str):
    """The factory an installed package declares under `group`, or one InputError line naming what is missing."""
    found = list(entry_points(group=group, name=name))
    if not found:
        raise InputError(where, missing)
    try:
        return found[0].load()
    except ImportError as err:
        raise InputError(where, f"{missing}: {err}") from None


def policy_env_options(policy: str | None, task: str) -> dict:
    """The cameras (and frame size) a LeRobot policy reads, for a LIBERO env to render: its
    `observation.images.image` / `image2` features are LIBERO's agentview / wrist cameras."""
    if not policy or not is_libero_name(task):
        return {}
    try:
        feats = json.loads((Path(policy) / "config.json").read_text())["input_features"]
    except (OSError, ValueError, KeyError) as err:
        raise InputError(policy, f"not a LeRobot policy folder (config.json: {err})") from None
    cams = [(POLICY_CAMERAS[k], f["shape"]) for k, f in feats.items() if k in POLICY_CAMERAS]
    return {"cameras": tuple(c for c, _ in cams), "image_size": int(cams[0][1][-2])} if cams else {}


def make_nominal(path: str, env, device: str = "cpu", replan_every: int = REPLAN_EVERY) -> ChunkPolicy:
    """A policy folder as the frozen nominal of `env` (its instruction and action size), from the
    package that declares the loader (collect and eval share it; cerevla_data cannot import it)."""
    load = _plugin(NOMINAL_GROUP, "lerobot", path, "a policy nominal needs the models extra (pip install -e .[models])")
    return load(path, replan_every, env.task.instruction, device, action_dim=getattr(env, "action_dim", 6))
