"""The task registry: RLBench's 18 tasks under their RLBench names, with the paper's short names
as aliases (`TASKS`, what "all" means), and the paper's real-world tasks in simulation
(`REAL_TASKS`), which get_task finds as well."""

from __future__ import annotations

import functools

from cpjax.errors import BadInput
from cpjax.schema import words
from cpjax.sim.tasks.base import Task
from cpjax.sim.tasks.close_jar import CloseJar
from cpjax.sim.tasks.insert_onto_square_peg import InsertOntoSquarePeg
from cpjax.sim.tasks.light_bulb_in import LightBulbIn
from cpjax.sim.tasks.meat_off_grill import MeatOffGrill
from cpjax.sim.tasks.open_drawer import OpenDrawer
from cpjax.sim.tasks.place_cups import PlaceCups
from cpjax.sim.tasks.place_shape_in_shape_sorter import PlaceShapeInShapeSorter
from cpjax.sim.tasks.place_wine_at_rack_location import PlaceWineAtRackLocation
from cpjax.sim.tasks.push_buttons import PushButtons
from cpjax.sim.tasks.put_groceries_in_cupboard import PutGroceriesInCupboard
from cpjax.sim.tasks.put_item_in_drawer import PutItemInDrawer
from cpjax.sim.tasks.put_money_in_safe import PutMoneyInSafe
from cpjax.sim.tasks.reach_and_drag import ReachAndDrag
from cpjax.sim.tasks.slide_block import SlideBlockToColorTarget
from cpjax.sim.tasks.stack_blocks import StackBlocks
from cpjax.sim.tasks.stack_cups import StackCups
from cpjax.sim.tasks.stack_two_blocks import StackTwoBlocks
from cpjax.sim.tasks.sweep_to_dustpan_of_size import SweepToDustpanOfSize
from cpjax.sim.tasks.turn_tap import TurnTap

# Registration order builds the instruction vocabulary: new tasks are appended, never inserted.
TASKS: dict[str, Task] = {t.name: t for t in (
    PushButtons(), SlideBlockToColorTarget(), StackBlocks(), OpenDrawer(), TurnTap(), CloseJar(), ReachAndDrag(),
    InsertOntoSquarePeg(), MeatOffGrill(), PlaceCups(), PlaceWineAtRackLocation(), PutGroceriesInCupboard(),
    PutItemInDrawer(), PutMoneyInSafe(), LightBulbIn(), PlaceShapeInShapeSorter(), StackCups(), SweepToDustpanOfSize(),
)}
# The paper's real-world tasks (its Section 4.5), simulated: not RLBench's, so not in "all".
REAL_TASKS: dict[str, Task] = {t.name: t for t in (StackTwoBlocks(), StackTwoBlocks(bottles=True))}
ALIASES = {"push buttons": "push_buttons", "slide block": "slide_block_to_color_target",
           "stack blocks": "stack_blocks", "open drawer": "open_drawer", "turn tap": "turn_tap",
           "close jar": "close_jar", "drag stick": "reach_and_drag", "insert peg": "insert_onto_square_peg",
           "meat off grill": "meat_off_grill", "place cups": "place_cups",
           "place wine": "place_wine_at_rack_location", "put in cupboard": "put_groceries_in_cupboard",
           "put in drawer": "put_item_in_drawer", "put in safe": "put_money_in_safe",
           "screw bulb": "light_bulb_in", "sort shape": "place_shape_in_shape_sorter",
           "stack cups": "stack_cups", "sweep to dustpan": "sweep_to_dustpan_of_size",
           "stack 2 blocks": "stack_two_blocks", "stack 2 blocks in between the bottles": "stack_two_blocks_between_bottles"}


class UnknownTask(BadInput):
    """A task name that is not registered (or no task at all)."""


def get_task(name: str) -> Task:
    """The task registered under `name` (or a paper alias); UnknownTask listing the known ones."""
    key = ALIASES.get(name.strip().lower().replace("-", " "), name.strip())
    known = {**TASKS, **REAL_TASKS}
    if key not in known:
        raise UnknownTask(f"unknown task {name!r}; known tasks: {', '.join(sorted(known))}")
    return known[key]


def get_tasks(names: str) -> list[Task]:
    """The tasks of a comma-separated list ("all": RLBench's 18, `TASKS`); UnknownTask for
    an unknown name or an empty list."""
    if names.strip() == "all":
        return list(TASKS.values())
    tasks = [get_task(n) for n in names.split(",") if n.strip()]
    if not tasks:
        raise UnknownTask("no task given: name at least one task")
    return tasks


@functools.lru_cache(maxsize=1)
def vocabulary() -> tuple[str, ...]:
    """The words of every registered task's instructions (all variations), first appearance
    first, tasks in registration order (RLBench's, then the real-world ones): registering a task
    only appends words."""
    seen: dict[str, None] = {}
    for task in (*TASKS.values(), *REAL_TASKS.values()):
        for v in range(task.n_variations):
            for w in words(task.instruction(v)):
                seen.setdefault(w, None)
    return tuple(seen)


__all__ = ["Task", "TASKS", "REAL_TASKS", "ALIASES", "UnknownTask", "get_task", "get_tasks", "vocabulary"]
