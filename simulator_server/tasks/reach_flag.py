"""reach_flag: walk to the red flag."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task


class ReachFlag(Task):
    """Reach the red flag.

    | | |
    |---|---|
    | room | rectangle or L, sides 6–20 m |
    | objects | one red flag on a pole (0.5 m × 0.8 m, the cloth at 0.38-0.78 m), at least 1 m from the walls |
    | start | random free spot and heading, at least 2 m from the flag |
    | success | the agent's body within `reach` (0.25 m) of the flag: reward +1, terminated |
    | failure | none but the time limit (truncated) |
    | teacher | heads for the flag once seen (memory) or while seen (visual); turns left to search |
    | time limit | 450 frames (the teacher's longest of 1,000 rounds, 417, rounded up) |

    Version history: v1, the world's second version (camera at 0.4 m looking 6° down, cached textures);
    v0, the first (camera at 1.25 m).
    """

    name = "reach_flag"
    gym_name = "ReachFlag"
    time_limit = 450

    @dataclass(frozen=True)
    class Params:
        """Placement."""

        flag_margin: float = 1.0  # from the walls

    def generate(self, rng: np.random.Generator) -> None:
        """A room, a flag, the agent somewhere else."""
        room = make_room(rng, self.config.room)
        self.world.build(rng, room)
        flag = room.sample_point(rng, margin=self.params.flag_margin)
        start = room.sample_point(
            rng, margin=self.config.agent.radius + 0.3, avoid=[(flag, self.config.task.min_target_distance)]
        )
        self.flag = self.world.add_object("flag", flag, 0.05, (220, 30, 30))
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi))

    def targets(self) -> list[Target]:
        """The flag."""
        return [Target(0, self.flag.position, 0.25)]

    def evaluate(self) -> Outcome:
        """Success on reaching the flag."""
        if self.reached(self.flag.position, self.flag.radius):
            return Outcome(self.config.rewards.success, terminated=True, success=True, events=["reached_flag"])
        return Outcome()
