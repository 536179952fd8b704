"""A task of one's own in one small file: walk to the flag in the middle of the room.

Served over TCP by naming this module (run from examples/, or with it on the Python path):

    simulator-server serve --import custom_task --port 5555
    agent-client collect --task reach_centre --frames 2000 --sim 127.0.0.1:5555 --out data/centre

or with servers started by the agent itself, which pass `--import` on to them:

    agent-client collect --task reach_centre --frames 2000 --import custom_task --out data/centre
    agent-client evaluate --task reach_centre --import custom_task --model models/centre.safetensors

In Python, `import custom_task` registers it and `gymnasium.make("ActiveNav/ReachCentre-v1")` makes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_server import register_task
from simulator_server.rooms import make_room
from simulator_server.tasks import Outcome, Target, Task


class ReachCentre(Task):
    """Walk to the flag in the middle of the room.

    | | |
    |---|---|
    | room | rectangle, sides 6–20 m |
    | objects | one red flag at `where` of the room's bounds (the middle by default) |
    | start | random free spot and heading, at least 2 m from the flag |
    | success | within reach of the flag: +1, terminated |
    | failure | the time limit (truncated) |
    | teacher | heads for the flag once seen (memory) or while seen (visual); turns left to search |
    | time limit | 600 frames |
    """

    name = "reach_centre"
    gym_name = "ReachCentre"
    time_limit = 600

    @dataclass(frozen=True)
    class Params:
        """Where the flag stands, as a fraction of the room's bounds."""

        where: float = 0.5

    def generate(self, rng: np.random.Generator) -> None:
        """A rectangular room, the flag at `where`, the agent somewhere else."""
        room = make_room(rng, self.config.room, allow_l=False)
        self.world.build(rng, room)
        x0, y0, x1, y1 = room.bounds
        w = self.params.where
        centre = np.array([x0 + w * (x1 - x0), y0 + w * (y1 - y0)])
        self.flag = self.world.add_object("flag", centre, 0.05, (220, 30, 30))
        start = room.sample_point(rng, margin=0.6, avoid=[(self.flag.position, 2.0)])
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi))

    def targets(self) -> list[Target]:
        """The flag."""
        return [Target(0, self.flag.position, 0.25)]

    def evaluate(self) -> Outcome:
        """Success on reaching the flag."""
        if self.reached(self.flag.position, self.flag.radius):
            return Outcome(1.0, terminated=True, success=True, events=["reached_centre"])
        return Outcome()


register_task(ReachCentre)
