"""Tasks registered by name, in the dm_control spirit: a Task is separate from the Physics."""

from __future__ import annotations

from cerevla_data.sim.tasks.base import Task
from cerevla_data.sim.tasks.orange_basket import OrangeBasket

TASKS: dict[str, type[Task]] = {OrangeBasket.name: OrangeBasket}
DEFAULT_TASK = OrangeBasket.name


def make_task(name: str, **kwargs) -> Task:
    try:
        return TASKS[name](**kwargs)
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known: {', '.join(sorted(TASKS))}") from None
