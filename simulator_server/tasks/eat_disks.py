"""eat_disks: eat as many black disks as the time allows."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_server.geometry import distance
from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.world import Entity


class EatDisks(Task):
    """Eat disks; the score is the count.

    | | |
    |---|---|
    | room | rectangle, sides 20–30 m |
    | floor | three black disks, 1.5 m across; an eaten disk reappears at a random free spot |
    | start | random free spot and heading |
    | reward | +1 per disk eaten (the agent's centre inside it); `score` counts them |
    | end | the time limit only (truncated); `info["is_success"]` is absent (there is no success) |
    | teacher | heads for the nearest disk it knows of (memory) or sees (visual) |
    | time limit | 500 frames |

    The disks are near-black (12, 12, 12): the darkest texel of any floor (every palette entry, style and
    variant) has 5.5 times a disk's luminance, the median floor 6.7 times (`tests/test_sim_env.py` measures
    it), so they stand out in every round.

    Version history: v1, the world's second version (camera at 0.4 m looking 6° down: a disk under the
    bottom edge of the frame is not seen); v0, the first (camera at 1.25 m).
    """

    name = "eat_disks"
    gym_name = "EatDisks"
    time_limit = 500
    has_success = False

    @dataclass(frozen=True)
    class Params:
        """Sizes and colours."""

        disk_radius: float = 0.75
        disk_count: int = 3
        room_min_side: float = 20.0
        room_max_side: float = 30.0
        disk_colour: tuple[int, int, int] = (12, 12, 12)

    def generate(self, rng: np.random.Generator) -> None:
        """A large room, the agent, three disks."""
        p = self.params
        room = make_room(rng, self.config.room, min_side=p.room_min_side, max_side=p.room_max_side, allow_l=False)
        self.world.build(rng, room)
        self.rng = rng
        start = room.sample_point(rng, margin=1.0)
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi))
        self.disks: list[tuple[int, Entity]] = []
        self.next_key = 0
        for _ in range(p.disk_count):
            self._new_disk()

    def _new_disk(self) -> None:
        r = self.params.disk_radius
        avoid = [(e.position, 2 * r + 0.5) for _, e in self.disks]
        avoid.append((self.world.position, r + self.config.agent.radius + 0.5))
        centre = self.world.room.sample_point(self.rng, margin=r + 0.5, avoid=avoid)
        entity = Entity("disk", centre, r, (10, 10, 10))
        self.world.entities.append(entity)
        self._paint(centre, self.params.disk_colour)
        self.disks.append((self.next_key, entity))
        self.next_key += 1

    def _paint(self, centre: np.ndarray, colour: tuple[int, int, int] | None) -> None:
        r = self.params.disk_radius
        region = (centre[0] - r - 0.1, centre[1] - r - 0.1, centre[0] + r + 0.1, centre[1] + r + 0.1)
        self.world.paint_floor(region, lambda xs, ys: np.hypot(xs - centre[0], ys - centre[1]) <= r, colour)

    def targets(self) -> list[Target]:
        """The disks on the floor now."""
        return [Target(k, e.position, self.params.disk_radius, on_floor=True) for k, e in self.disks]

    def evaluate(self) -> Outcome:
        """+1 for each disk the agent's centre is in; each is replaced."""
        r = self.params.disk_radius
        p = self.world.position
        outcome = Outcome()
        for item in list(self.disks):
            _, entity = item
            if distance(p, entity.position) < r:
                self.disks.remove(item)
                self.world.entities.remove(entity)
                self._paint(entity.position, None)  # disks never overlap: erasing one leaves the others
                self._new_disk()
                self.score += 1
                outcome.reward += self.config.rewards.disk
                outcome.events.append("ate_disk")
        return outcome
