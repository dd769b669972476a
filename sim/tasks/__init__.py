"""Task registry: the paper's four tasks by name.

``TASKS`` maps a name to the task's class; :func:`get_task` returns an instance and names the
known tasks when asked for an unknown one.
"""

from __future__ import annotations

from sim.tasks.base import Task
from sim.tasks.move_block import MoveBlock
from sim.tasks.move_pen import MovePen
from sim.tasks.open_curtain import OpenCurtain
from sim.tasks.wipe_table import WipeTable

TASKS: dict[str, type[Task]] = {
    cls.name: cls for cls in (MovePen, MoveBlock, OpenCurtain, WipeTable)
}


def get_task(name: str) -> Task:
    """The registered task called ``name``; raises KeyError listing the known names."""
    try:
        return TASKS[name]()
    except KeyError:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}") from None


__all__ = ["TASKS", "Task", "get_task"]
