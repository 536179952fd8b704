"""The tasks, by name. `register_task` adds one (the four built-in ones, or a user's own)."""

from __future__ import annotations

from protocol.plugins import register_class
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.tasks.eat_disks import EatDisks
from simulator_server.tasks.follow_line import FollowLine
from simulator_server.tasks.reach_correct_object import ReachCorrectObject
from simulator_server.tasks.reach_flag import ReachFlag

TASKS: dict[str, type[Task]] = {}
"""Every registered task by its wire name; the server lists and serves exactly these."""


def register_task(cls: type[Task]) -> str:
    """List `cls` in `TASKS` and register its Gymnasium id `ActiveNav/{gym_name}-v{version}`; returns the id.

    Registering the same class again is a no-op; another class under a taken name is an error.
    """
    register_class(TASKS, cls, "task", "name", "gym_name")
    from simulator_server.env import register_env  # env imports this module: register lazily

    return register_env(cls)


__all__ = [
    "TASKS",
    "EatDisks",
    "FollowLine",
    "Outcome",
    "ReachCorrectObject",
    "ReachFlag",
    "Target",
    "Task",
    "register_task",
]
