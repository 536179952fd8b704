"""What a task is: how a round is generated, what the teacher aims for, and how a step ends."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from simulator_server.geometry import distance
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
    """Base of every task. A subclass sets the class attributes below and implements `generate`, `targets` and
    `evaluate`; `register_task` (in `simulator_server.tasks`) lists it and gives it a Gymnasium id.

    Its own numbers go in a nested frozen dataclass `Params` (read as `self.params`; `WorldConfig.task.params`
    overrides fields by task name), its time limit in `time_limit` (`WorldConfig.task.time_limits` overrides).
    """

    name: ClassVar[str] = ""  # the wire name, e.g. "reach_flag"
    gym_name: ClassVar[str] = ""  # the Gymnasium id is ActiveNav/{gym_name}-v{version}, e.g. ReachFlag
    version: ClassVar[int] = 1  # bumped whenever the task's frames or rules change (Gymnasium's convention)
    time_limit: ClassVar[int] = 500  # frames; measured with `simulator-server time-limits`
    has_success: ClassVar[bool] = True  # False where the round is scored, not won (eat_disks)
    follows_path: ClassVar[bool] = False  # True where the teacher follows `path_waypoint()` (follow_line)

    @dataclass(frozen=True)
    class Params:
        """The task's own numbers (none by default)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.config = world.config
        self.params = self.resolve_params(world.config.task.params.get(self.name, {}))
        self.score = 0

    @classmethod
    def resolve_params(cls, overrides: dict[str, Any]) -> Any:
        """`Params()` with `overrides` applied; an unknown name is a clear error."""
        known = {f.name for f in dataclasses.fields(cls.Params)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown {cls.name} parameters {unknown}; known: {sorted(known)}")
        return dataclasses.replace(cls.Params(), **overrides)

    @classmethod
    def limit(cls, config: Any) -> int:
        """The time limit in frames under `config` (a `WorldConfig`): its override, else the task's own."""
        return int(config.task.time_limits.get(cls.name, cls.time_limit))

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
        return distance(self.world.position, point) < gap
