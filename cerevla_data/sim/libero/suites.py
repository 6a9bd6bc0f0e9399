"""LIBERO suites and task names, found without importing LIBERO (which imports torch).

A task is named `<suite>/<bddl file stem>`, e.g. `libero_goal/put_the_bowl_on_the_plate` or
`libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it`. The files come from the
installed `hf-libero` package (the `libero` extra); without it no LIBERO task is known.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

# Episode step caps as LIBERO's evaluation uses them (LeRobot's LIBERO env: max steps per suite).
STEP_CAPS = {"libero_goal": 300, "libero_10": 520}
SUITES = tuple(STEP_CAPS)
ROBOT_TYPE = "panda"  # the LeRobot robot type of LIBERO's datasets
# Tasks the scripted expert covers (its success over the 50 init states: benchmarks/libero_success.py,
# figures in benchmarks/README.md). The others load, step, restore and label; the expert does not solve them.
COVERED = tuple(f"libero_goal/{t}" for t in (
    "put_the_bowl_on_the_plate", "open_the_middle_drawer_of_the_cabinet", "turn_on_the_stove",
    "put_the_bowl_on_the_stove", "put_the_bowl_on_top_of_the_cabinet", "put_the_cream_cheese_in_the_bowl",
    "put_the_wine_bottle_on_top_of_the_cabinet", "open_the_top_drawer_and_put_the_bowl_inside",
    "push_the_plate_to_the_front_of_the_stove",
)) + tuple(f"libero_10/{t}" for t in (
    "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
    "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
    "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
    "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
    "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
    "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
    "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
))
INSTALL_HINT = "the LIBERO backend needs the `libero` extra: `make libero` (creates .venv-libero)"


@dataclass(frozen=True)
class TaskFiles:
    suite: str
    name: str
    bddl: Path
    init_states: Path

    @property
    def full_name(self) -> str:
        return f"{self.suite}/{self.name}"

    @property
    def language(self) -> str:
        """The instruction LIBERO's benchmark (and LeRobot's LIBERO env) gives a policy: the file
        name in words, without LIBERO-100's scene prefix ("KITCHEN_SCENE3_")."""
        words = self.name.split("_")
        if self.name[0].isupper():
            words = words[next(i for i, w in enumerate(words) if w.startswith("SCENE")) + 1 :]
        return " ".join(words)


def is_libero_name(name: str) -> bool:
    suite, sep, task = name.partition("/")
    return suite in SUITES and bool(sep and task)


@lru_cache(maxsize=1)
def package_root() -> Path | None:
    """The installed `libero/libero` folder (bddl_files, init_files, assets), or None."""
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        return None
    root = Path(next(iter(spec.submodule_search_locations))) / "libero"
    return root if (root / "bddl_files").is_dir() else None


def task_names(suite: str | None = None) -> list[str]:
    root = package_root()
    if root is None:
        return []
    suites = SUITES if suite is None else (suite,)
    return [f"{s}/{p.stem}" for s in suites for p in sorted((root / "bddl_files" / s).glob("*.bddl"))]


def task_files(name: str) -> TaskFiles:
    """The BDDL and init-state files of a task; KeyError with a one-line reason if unknown."""
    suite, _, stem = name.partition("/")
    if suite not in SUITES:
        raise KeyError(f"{name!r} is not a LIBERO task name (<suite>/<task>, suites: {', '.join(SUITES)})")
    root = package_root()
    if root is None:
        raise KeyError(f"{name!r}: {INSTALL_HINT}")
    bddl = root / "bddl_files" / suite / f"{stem}.bddl"
    if not bddl.is_file():
        known = ", ".join(n.partition("/")[2] for n in task_names(suite))
        raise KeyError(f"unknown LIBERO task {name!r}; {suite} has: {known}")
    return TaskFiles(suite, stem, bddl, root / "init_files" / suite / f"{stem}.pruned_init")
