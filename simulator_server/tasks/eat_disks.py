"""eat_disks: eat as many black disks as the time allows.

| | |
|---|---|
| room | rectangle, sides 20–30 m |
| floor | three black disks, 1.5 m across; an eaten disk reappears at a random free spot |
| start | random free spot and heading |
| reward | +1 per disk eaten (the agent's centre inside it); `score` counts them |
| end | the time limit only (truncated) |
| teacher target | the nearest disk it knows of (memory) or sees (visual) |
"""

from __future__ import annotations

import numpy as np

from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.textures import DISK_COLOUR
from simulator_server.world import Entity


class EatDisks(Task):
    """Eat disks; the score is the count."""

    name = "eat_disks"
    has_success = False

    def generate(self, rng: np.random.Generator) -> None:
        """A large room, the agent, three disks."""
        cfg = self.config.task
        room = make_room(rng, self.config.room, min_side=cfg.disk_room_min_side, max_side=cfg.disk_room_max_side,
                         allow_l=False)  # fmt: skip
        self.world.build(rng, room)
        self.rng = rng
        start = room.sample_point(rng, margin=1.0)
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi))
        self.disks: list[tuple[int, Entity]] = []
        self.next_key = 0
        for _ in range(cfg.disk_count):
            self._new_disk()

    def _new_disk(self) -> None:
        r = self.config.task.disk_radius
        avoid = [(e.position, 2 * r + 0.5) for _, e in self.disks]
        avoid.append((self.world.position, r + self.config.agent.radius + 0.5))
        centre = self.world.room.sample_point(self.rng, margin=r + 0.5, avoid=avoid)
        entity = Entity("disk", centre, r, (10, 10, 10))
        self.world.entities.append(entity)
        self.world.paint_floor(self._region(centre), self._painter(centre))
        self.disks.append((self.next_key, entity))
        self.next_key += 1

    def _region(self, centre: np.ndarray) -> tuple[float, float, float, float]:
        r = self.config.task.disk_radius + 0.1
        return (centre[0] - r, centre[1] - r, centre[0] + r, centre[1] + r)

    def _painter(self, centre: np.ndarray):
        r = self.config.task.disk_radius

        def paint(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return np.hypot(xs - centre[0], ys - centre[1]) <= r, DISK_COLOUR

        return paint

    def targets(self) -> list[Target]:
        """The disks on the floor now."""
        return [Target(k, e.position, self.config.task.disk_radius, on_floor=True) for k, e in self.disks]

    def evaluate(self) -> Outcome:
        """+1 for each disk the agent's centre is in; each is replaced."""
        r = self.config.task.disk_radius
        p = self.world.position
        outcome = Outcome()
        for item in list(self.disks):
            _, entity = item
            if np.linalg.norm(p - entity.position) < r:
                self.disks.remove(item)
                self.world.entities.remove(entity)
                self.world.restore_floor(self._region(entity.position))
                # repaint neighbours the restore may have touched
                for _, other in self.disks:
                    self.world.paint_floor(self._region(other.position), self._painter(other.position))
                self._new_disk()
                self.score += 1
                outcome.reward += self.config.rewards.disk
                outcome.events.append("ate_disk")
        return outcome
