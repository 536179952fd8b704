"""reach_correct_object: walk to the gold trophy, not to the gold wrong object."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.textures import WRONG_OBJECTS


class ReachCorrectObject(Task):
    """Reach the trophy; touching the wrong object fails.

    | | |
    |---|---|
    | room | rectangle or L, sides 6–20 m |
    | objects | two solid stone pedestals (0.3 m radius, 0.4 m tall) carrying a gold trophy and a gold ball, |
    | | bottle, lamp or weight (0.5 m) |
    | start | random free spot and heading, at least 2 m from both |
    | success | the body within `reach` of the trophy's pedestal: reward +1, terminated |
    | failure | the body within `reach` of the wrong object's pedestal: reward −1, terminated; or the time limit |
    | teacher | heads for the trophy; its path keeps out of the wrong object's reach |
    | time limit | 500 frames (the memory teacher's longest of 1,000 rounds, 468, rounded up) |

    Version history: v1, the world's second version (camera at 0.4 m looking 6° down, cached textures);
    v0, the first (camera at 1.25 m).
    """

    name = "reach_correct_object"
    gym_name = "ReachCorrectObject"
    time_limit = 500

    @dataclass(frozen=True)
    class Params:
        """Sizes and placement."""

        pedestal_radius: float = 0.3
        margin: float = 1.2  # pedestals from the walls
        trophy_colour: tuple[int, int, int] = (235, 195, 60)  # on the top-down view
        wrong_colour: tuple[int, int, int] = (150, 110, 40)

    def generate(self, rng: np.random.Generator) -> None:
        """A room, two pedestals with their objects, the agent."""
        p = self.params
        room = make_room(rng, self.config.room)
        self.world.build(rng, room)
        spacing = self.config.task.min_target_distance
        trophy = room.sample_point(rng, margin=p.margin)
        wrong = room.sample_point(rng, margin=p.margin, avoid=[(trophy, spacing)])
        start = room.sample_point(
            rng, margin=self.config.agent.radius + 0.3, avoid=[(trophy, spacing), (wrong, spacing)]
        )
        self.wrong_kind = WRONG_OBJECTS[int(rng.integers(len(WRONG_OBJECTS)))]
        r = p.pedestal_radius
        self.trophy = self.world.add_object("trophy", trophy, r, p.trophy_colour)
        self.wrong = self.world.add_object(self.wrong_kind, wrong, r, p.wrong_colour)
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi), pillars=[(trophy, r), (wrong, r)])

    def targets(self) -> list[Target]:
        """The trophy."""
        return [Target(0, self.trophy.position, self.params.pedestal_radius)]

    def obstacles(self) -> list[tuple[np.ndarray, float]]:
        """The wrong object's pedestal, grown by the reach that would fail the round."""
        return [(self.wrong.position, self.wrong.radius + self.config.task.reach + 0.05)]

    def evaluate(self) -> Outcome:
        """Success at the trophy, failure at the wrong object."""
        if self.reached(self.trophy.position, self.trophy.radius):
            return Outcome(self.config.rewards.success, terminated=True, success=True, events=["reached_trophy"])
        if self.reached(self.wrong.position, self.wrong.radius):
            return Outcome(self.config.rewards.failure, terminated=True, events=[f"reached_{self.wrong_kind}"])
        return Outcome()
