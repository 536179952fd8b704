"""reach_correct_object: walk to the gold trophy, not to the gold wrong object.

| | |
|---|---|
| room | rectangle or L, sides 6–20 m |
| objects | two solid stone pedestals (0.3 m radius): a gold trophy; a gold ball, bottle, lamp or weight |
| start | random free spot and heading, at least 2 m from both |
| success | the body within `reach` of the trophy's pedestal: reward +1, terminated |
| failure | the body within `reach` of the wrong object's pedestal: reward −1, terminated; or the time limit |
| teacher target | the trophy; its path keeps out of the wrong object's reach |
"""

from __future__ import annotations

import numpy as np

from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.textures import WRONG_OBJECTS


class ReachCorrectObject(Task):
    """Reach the trophy; touching the wrong object fails."""

    name = "reach_correct_object"

    def generate(self, rng: np.random.Generator) -> None:
        """A room, two pedestals with their objects, the agent."""
        cfg = self.config.task
        room = make_room(rng, self.config.room)
        self.world.build(rng, room)
        spacing = cfg.min_target_distance
        trophy = room.sample_point(rng, margin=1.2)
        wrong = room.sample_point(rng, margin=1.2, avoid=[(trophy, spacing)])
        start = room.sample_point(
            rng, margin=self.config.agent.radius + 0.3, avoid=[(trophy, spacing), (wrong, spacing)]
        )
        self.wrong_kind = WRONG_OBJECTS[int(rng.integers(len(WRONG_OBJECTS)))]
        r = cfg.pedestal_radius
        self.trophy = self.world.add_object("trophy", trophy, r, (235, 195, 60))
        self.wrong = self.world.add_object(self.wrong_kind, wrong, r, (150, 110, 40))
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi), pillars=[(trophy, r), (wrong, r)])

    def targets(self) -> list[Target]:
        """The trophy."""
        return [Target(0, self.trophy.position, self.config.task.pedestal_radius)]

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
