"""The model sources of a `DeployConfig`: the nominal chunk (every R ticks) and the residual.

Nominal (`--policy.type`): the twin's `ScriptedNominal` (the VLA stand-in), its `Expert`
(privileged reference), or any LeRobot policy folder (`cerevla_models.nominal.LeRobotChunkPolicy`).
Residual (`--residual.type`): a trained FRR (`frr:DIR`, found through an entry point) or the
twin's named stand-in `NoisyExpertResidual`.
"""

from __future__ import annotations

from typing import Any

from cerevla_data.errors import InputError
from cerevla_data.runtime.sources import bind, make_residual as from_spec
from cerevla_data.sim.policies import Expert, NominalConfig, ScriptedNominal
from cerevla_data.sim.policies.noisy_expert import NoisyExpertConfig, NoisyExpertResidual
from cerevla_data.sim.tasks import make_task
from cerevla_data.sim.units import ROBOT_TYPE


def make_nominal(cfg, robot) -> Any:
    """The nominal chunk source of a `DeployConfig` (its `policy` section)."""
    p = cfg.policy
    if p.type in ("scripted", "expert"):
        if not getattr(robot, "is_sim", False):
            raise InputError(None, f"--policy.type={p.type} drives the twin only; give --policy.path=DIR on a real robot")

        if p.type == "expert":
            return Expert(robot.twin)
        return ScriptedNominal(robot.twin, NominalConfig(replan_every=p.replan_every, imperfection=p.imperfection))
    from cerevla_models.nominal import LeRobotChunkPolicy

    task = p.task
    if task is None:
        task = robot.twin.task.instruction if getattr(robot, "is_sim", False) else ""
    return LeRobotChunkPolicy.from_pretrained(p.path, p.replan_every, task, p.device, p.use_amp)


def make_residual(cfg, robot, nominal=None) -> Any | None:
    """The residual source of a `DeployConfig` (its `residual` section), or None when the mode has
    none. The stand-in shares the expert when the nominal is one."""
    if not cfg.execution_mode.residual:
        return None
    r = cfg.residual
    if r.type == "noisy_expert":
        expert = nominal if isinstance(nominal, Expert) else Expert(robot.twin)
        return NoisyExpertResidual(expert, NoisyExpertConfig(r.bias_std, r.noise_std, r.max_delta, r.alpha))
    source = from_spec(r.spec, device=r.device)
    # the deploy loop drives the SO-101; a VLA's instruction (--policy.task) names the task, else the twin task's
    bind(source, ROBOT_TYPE, getattr(cfg.policy, "task", None) or make_task(cfg.task).instruction)
    return source
