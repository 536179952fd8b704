"""ActiveNav simulator: a deterministic first-person world, four tasks and their teachers.

Importing it registers the Gymnasium environments of the built-in tasks: `ActiveNav/ReachFlag-v1`,
`ActiveNav/FollowLine-v1`, `ActiveNav/ReachCorrectObject-v1` and `ActiveNav/EatDisks-v1` (`ENV_IDS`).
A task of your own: subclass `simulator_server.tasks.Task` and call `register_task(YourTask)`.
"""

from __future__ import annotations

from simulator_server.config import WORLD_VERSION
from simulator_server.tasks import TASKS, EatDisks, FollowLine, ReachCorrectObject, ReachFlag, register_task

ENV_IDS: dict[str, str] = {
    register_task(cls): cls.name for cls in (ReachFlag, FollowLine, ReachCorrectObject, EatDisks)
}
"""The built-in tasks' Gymnasium ids → task names."""

__all__ = ["ENV_IDS", "TASKS", "WORLD_VERSION", "register_task"]
