"""The four tasks, by name."""

from __future__ import annotations

from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.tasks.eat_disks import EatDisks
from simulator_server.tasks.follow_line import FollowLine
from simulator_server.tasks.reach_correct_object import ReachCorrectObject
from simulator_server.tasks.reach_flag import ReachFlag

TASKS: dict[str, type[Task]] = {t.name: t for t in (ReachFlag, FollowLine, ReachCorrectObject, EatDisks)}

__all__ = ["TASKS", "EatDisks", "FollowLine", "Outcome", "ReachCorrectObject", "ReachFlag", "Target", "Task"]
