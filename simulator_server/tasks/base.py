"""What a task is: how a round is generated, what the teacher aims for, and how a step ends."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from simulator_server.world import World


@dataclass
class Target:
    """Something the teacher may head for; `key` tells targets apart across frames (memory mode)."""

    key: int
    position: np.ndarray
    half_width: float
    on_floor: bool = False


@dataclass
class Outcome:
    """What the task says about the step just taken."""

    reward: float = 0.0
    terminated: bool = False
    success: bool = False
    events: list[str] = field(default_factory=list)


class Task:
    """Base of the four tasks. Subclasses implement `generate`, `targets` and `evaluate`."""

    name: ClassVar[str] = ""
    has_success: ClassVar[bool] = True  # False where the round is scored, not won (eat_disks)
    follows_path: ClassVar[bool] = False  # True where the teacher follows `path_waypoint()` (follow_line)

    def __init__(self, world: World) -> None:
        self.world = world
        self.config = world.config
        self.score = 0

    def generate(self, rng: np.random.Generator) -> None:
        """Build the round: room, objects, floor paint, the agent's start."""
        raise NotImplementedError

    def targets(self) -> list[Target]:
        """What the teacher may head for right now."""
        raise NotImplementedError

    def obstacles(self) -> list[tuple[np.ndarray, float]]:
        """Circles the teacher's path must keep out of (beyond the walls)."""
        return []

    def path_waypoint(self) -> np.ndarray | None:
        """For tasks whose teacher follows a known path (the line) rather than a target: the next point."""
        return None

    def evaluate(self) -> Outcome:
        """Judge the state after a step (success, failure, points)."""
        raise NotImplementedError

    def reached(self, point: np.ndarray, radius: float) -> bool:
        """Whether the agent's body is within `reach` of a round thing of `radius` at `point`."""
        gap = self.config.task.reach + self.config.agent.radius + radius
        return float(np.linalg.norm(self.world.position - point)) < gap
