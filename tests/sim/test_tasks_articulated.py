"""The articulated tasks (open_drawer, turn_tap): registration after the core tasks, aliases,
and RLBench's option order in the instructions. Sampling, success at reset and after the
expert are checked for every registered task by tests/sim/test_tasks.py."""

import re

import pytest
from test_tasks import _template_regex

from cpjax.sim.tasks import ALIASES, TASKS, get_task

NAMES = ("open_drawer", "turn_tap")


def test_registered_after_the_core_tasks_with_aliases():
    # Appended: the instruction vocabulary follows registration order.
    assert tuple(TASKS)[3:5] == NAMES
    assert ALIASES["open drawer"] == "open_drawer" and ALIASES["turn tap"] == "turn_tap"
    assert get_task("open drawer") is TASKS["open_drawer"] and get_task("Turn-Tap") is TASKS["turn_tap"]
    # RLBench's variation counts (the paper's Table 6): 3 drawers, 2 taps.
    assert (TASKS["open_drawer"].n_variations, TASKS["turn_tap"].n_variations) == (3, 2)


def test_every_variation_has_its_instruction():
    drawer, tap = TASKS["open_drawer"], TASKS["turn_tap"]
    for task in (drawer, tap):
        rx = _template_regex(task.template)
        for v in range(task.n_variations):
            assert re.match(rx, task.instruction(v)), (task.name, task.instruction(v), rx)
        with pytest.raises(ValueError, match="out of range"):
            task.instruction(task.n_variations)
    # RLBench's option lists, in its order (rlbench/tasks/open_drawer.py, turn_tap.py).
    assert [drawer.instruction(v) for v in range(3)] == [f"open the {o} drawer" for o in ("bottom", "middle", "top")]
    assert [tap.instruction(v) for v in range(2)] == ["turn left tap", "turn right tap"]
