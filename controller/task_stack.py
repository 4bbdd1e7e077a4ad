"""The stack of tasks as a data structure: which tasks are in it, in which priority order,
which were removed and which are still to be pushed.

Every task has a fixed priority, its rank in the push order given at construction (task 1
highest).  The stack is kept in that order whatever the order of the edits, so a task
pushed or re-inserted goes to its priority level (compare sot-core's ``Sot``: push, remove,
up/down; here the levels follow the priorities, so there is no up/down)::

    stack = TaskStack(paper_tasks(s_star))   # pending: centre, alpha, area, third_order
    stack.push()                             # -> 0: centre at level 0
    stack.push("area")                       # -> 1 (alpha, still pending, ranks above it)
    stack.remove("centre")                   # -> 0, the level it left
    stack.reinsert("centre")                 # -> 0
    stack.levels                             # (Task centre, Task area)

No policy here: *when* to push, remove or re-insert is :mod:`controller.supervisor`'s.
"""

from __future__ import annotations

from collections.abc import Sequence

from controller.exceptions import ConfigError, StackError
from controller.tasks import Task


class TaskStack:
    """The tasks ``tasks`` (in push = priority order) split into three lists: in the stack
    (priority order), removed (in order of removal, last removed last) and pending (not
    pushed yet, in push order).  Raises ConfigError for no task or duplicate names;
    the edits raise :class:`~controller.exceptions.StackError` when impossible."""

    def __init__(self, tasks: Sequence[Task]) -> None:
        if not tasks:
            raise ConfigError("tasks", tasks, "at least one task is needed")
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            raise ConfigError("tasks", names, "task names must be unique")
        self.tasks: tuple[Task, ...] = tuple(tasks)
        self._by_name = {t.name: t for t in self.tasks}
        self._priority = {t.name: i for i, t in enumerate(self.tasks)}
        #: incremented at every edit (lets a user cache what it derives from the levels)
        self.version = 0
        self.reset()

    def reset(self) -> None:
        """Every task pending again, none in the stack or removed."""
        self._levels: list[Task] = []
        self._removed: list[Task] = []
        self._pending: list[Task] = list(self.tasks)
        self._changed()

    # ------------------------------------------------------------------ queries
    #: The tasks in the stack, level 0 (highest priority) first (read-only: use the edits).
    levels: tuple[Task, ...]
    #: Names of the tasks in the stack, in priority order.
    stack: tuple[str, ...]
    #: Names of the removed tasks (last removed last).
    removed: tuple[str, ...]
    #: Names of the tasks not pushed yet, in push order.
    pending: tuple[str, ...]

    def task(self, name: str) -> Task:
        """The task called ``name``; StackError if there is none."""
        try:
            return self._by_name[name]
        except KeyError:
            raise StackError(name, f"unknown task (known: {list(self._by_name)})") from None

    def level_of(self, name: str) -> int:
        """Level of ``name`` in the stack; StackError if it is not in it."""
        for i, task in enumerate(self._levels):
            if task.name == name:
                return i
        raise StackError(name, "not in the stack")

    def insertion_level(self, name: str) -> int:
        """The level ``name`` takes when pushed or re-inserted: after every stack task of
        higher priority."""
        p = self._priority[name]
        for i, other in enumerate(self._levels):
            if self._priority[other.name] > p:
                return i
        return len(self._levels)

    def with_task(self, name: str) -> tuple[list[Task], int]:
        """(the levels with ``name`` inserted at its level, that level), the stack unchanged:
        the stack a push or re-insertion would make."""
        level = self.insertion_level(name)
        levels = list(self._levels)
        levels.insert(level, self._by_name[name])
        return levels, level

    # ------------------------------------------------------------------ edits
    def push(self, name: str | None = None) -> int:
        """Push pending task ``name`` (default: the next in push order) at its priority
        level; returns the level."""
        if name is None:
            if not self._pending:
                raise StackError("<next>", "no pending task to push")
            name = self._pending[0].name
        task = self._take(self._pending, name, "not pending (in the stack, removed, or unknown)")
        return self._insert(task)

    def remove(self, name: str) -> int:
        """Take ``name`` out of the stack (any level) into the removed list; returns the
        level it left."""
        level = self.level_of(name)
        self._removed.append(self._levels.pop(level))
        self._changed()
        return level

    def reinsert(self, name: str) -> int:
        """Put removed task ``name`` back at its priority level; returns the level."""
        task = self._take(self._removed, name, "cannot reinsert: not removed")
        return self._insert(task)

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _take(pool: list[Task], name: str, reason: str) -> Task:
        for i, task in enumerate(pool):
            if task.name == name:
                return pool.pop(i)
        raise StackError(name, reason)

    def _insert(self, task: Task) -> int:
        level = self.insertion_level(task.name)
        self._levels.insert(level, task)
        self._changed()
        return level

    def _changed(self) -> None:
        self.version += 1
        self.levels = tuple(self._levels)
        self.stack = tuple(t.name for t in self._levels)
        self.removed = tuple(t.name for t in self._removed)
        self.pending = tuple(t.name for t in self._pending)
