"""The task registry: RLBench names, with the paper's short names as aliases."""

from __future__ import annotations

from cpjax.sim.tasks.base import Task
from cpjax.sim.tasks.open_drawer import OpenDrawer
from cpjax.sim.tasks.push_buttons import PushButtons
from cpjax.sim.tasks.slide_block import SlideBlockToColorTarget
from cpjax.sim.tasks.stack_blocks import StackBlocks
from cpjax.sim.tasks.turn_tap import TurnTap

# Registration order builds the instruction vocabulary: new tasks are appended, never inserted.
TASKS: dict[str, Task] = {t.name: t for t in (PushButtons(), SlideBlockToColorTarget(), StackBlocks(), OpenDrawer(),
                                              TurnTap())}
ALIASES = {"push buttons": "push_buttons", "slide block": "slide_block_to_color_target",
           "stack blocks": "stack_blocks", "open drawer": "open_drawer", "turn tap": "turn_tap"}


def get_task(name: str) -> Task:
    """The task registered under `name` (or a paper alias); ValueError listing the known ones."""
    key = ALIASES.get(name.strip().lower().replace("-", " "), name.strip())
    if key not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}")
    return TASKS[key]


__all__ = ["Task", "TASKS", "ALIASES", "get_task"]
