"""Which environment runs a task, and the parts an episode needs there.

`so101_orange_basket` runs on the SO-101 twin (raw MuJoCo, this package). `libero_goal/<task>`
and `libero_10/<task>` run on LIBERO (robosuite, `cerevla_data.sim.libero`, imported only when
such a task is asked for: it needs the `libero` extra and its own venv, docs/field-notes.md
"Replay backends (from the original plan)"). Both environments have the twin's surface (reset,
step, observe, snapshot/restore, relation, is_success, time_up, tick, control_dt); `parts(env)`
(`cerevla_data.sim.parts`) gives the privileged expert, the nominal stand-in, the robot's view and
the safety layer of its action space.
"""

from __future__ import annotations

from cerevla_data.errors import InputError
from cerevla_data.sim.libero.suites import INSTALL_HINT, STEP_CAPS, SUITES, is_libero_name, task_files, task_names
from cerevla_data.sim.libero.suites import ROBOT_TYPE as LIBERO_ROBOT
from cerevla_data.sim.parts import EnvParts, twin_parts
from cerevla_data.sim.tasks import TASKS
from cerevla_data.sim.twin import Twin
from cerevla_data.sim.units import ROBOT_TYPE


def known_tasks() -> list[str]:
    return sorted(TASKS) + task_names()


def describe_tasks() -> str:
    return f"{', '.join(sorted(TASKS))}, or {' / '.join(f'{s}/<task>' for s in SUITES)} (LIBERO)"


def check_task(task: str, flag: str = "--task") -> None:
    """One line naming the problem for an unknown task (or LIBERO without its extra)."""
    if task in TASKS:
        return
    if is_libero_name(task):
        try:
            task_files(task)
        except KeyError as err:
            raise InputError(None, f"{flag}: {err.args[0]}") from None
        return
    raise InputError(None, f"unknown {flag} {task!r} (unknown task); known: {describe_tasks()}")


def time_limit_of(task: str) -> int:
    """Episode step cap of a task (the twin's task limit; LIBERO's evaluation caps), without building it."""
    if is_libero_name(task):
        return STEP_CAPS[task.partition("/")[0]]
    return int(TASKS[task].time_limit_ticks)


def delta_actions(task: str) -> bool:
    """Whether a task's actions are increments (LIBERO's OSC deltas) rather than goal positions."""
    return delta_actions_of_robot(robot_type_of(task))


def delta_actions_of_robot(robot_type: str | None) -> bool:
    """The same from the robot that recorded a dataset (a frames table's `cerevla.robot_type`)."""
    return robot_type == LIBERO_ROBOT


def robot_type_of(task: str) -> str:
    """The LeRobot robot type that a task's episodes record."""
    return LIBERO_ROBOT if is_libero_name(task) else ROBOT_TYPE


def make_env(task: str, **options):
    """The environment of a task: the twin, or a LIBERO env (`options`: cameras=, image_size=)."""
    if is_libero_name(task):
        try:  # the libero extra: only a LIBERO task gets here
            from cerevla_data.sim.libero.env import LiberoEnv
        except ImportError as err:
            raise InputError(None, f"task {task!r}: cannot import LIBERO ({err}); {INSTALL_HINT}") from None
        return LiberoEnv(task, **options)
    return Twin(task)


def parts(env) -> EnvParts:
    """The expert, nominal stand-in, view and safety layer of the twin or of a LIBERO env."""
    if getattr(env, "robot_type", ROBOT_TYPE) != LIBERO_ROBOT:
        return twin_parts(env)
    from cerevla_data.sim.libero.parts import libero_parts  # the libero extra: only a LIBERO env gets here

    return libero_parts(env)
