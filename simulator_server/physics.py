"""pymunk physics of one round: static walls and pedestals, the agent a dynamic circle moved by velocity.

Walls are thick capsules whose inner face lies exactly on the room's boundary line, with low collision
slop and substeps, so that no action sequence can push the agent through a wall or a corner.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

from simulator_server.config import AgentConfig, PhysicsConfig
from simulator_server.rooms import Room


class Physics:
    """The agent's body in a room; `move(distance)` goes through the solver so contacts slide or stop."""

    def __init__(self, room: Room, agent: AgentConfig, config: PhysicsConfig, start: np.ndarray) -> None:
        self.config = config
        self.space = pymunk.Space()
        self.space.collision_slop = config.collision_slop
        self.space.iterations = 20
        r = config.wall_radius
        normals = room.inward_normals
        for (ax, ay, bx, by), n in zip(room.walls, normals, strict=True):
            d = np.array([bx - ax, by - ay])
            d /= np.linalg.norm(d)
            # Push the capsule out of the room by its radius, and past both ends, so its inner face is the wall.
            a = np.array([ax, ay]) - n * r - d * r
            b = np.array([bx, by]) - n * r + d * r
            shape = pymunk.Segment(self.space.static_body, tuple(a), tuple(b), r)
            shape.friction = 0.0
            shape.elasticity = 0.0
            self.space.add(shape)
        self.body = pymunk.Body(1.0, math.inf)
        self.body.position = (float(start[0]), float(start[1]))
        self.agent_shape = pymunk.Circle(self.body, agent.radius)
        self.agent_shape.friction = 0.0
        self.agent_shape.elasticity = 0.0
        self.space.add(self.body, self.agent_shape)
        self._keep(self.body.position)

    def add_pillar(self, centre: np.ndarray, radius: float) -> None:
        """A static round obstacle (a pedestal)."""
        shape = pymunk.Circle(self.space.static_body, radius, (float(centre[0]), float(centre[1])))
        shape.friction = 0.0
        self.space.add(shape)

    @property
    def position(self) -> np.ndarray:
        """The agent's centre: a read-only array, replaced (never changed) by each `move`."""
        return self._position

    def _keep(self, p: pymunk.Vec2d) -> None:
        self._position = np.array([p.x, p.y])
        self._position.flags.writeable = False

    def move(self, dx: float, dy: float) -> bool:
        """Try to move the agent by (dx, dy); returns True if something stopped part of the move."""
        before = self.body.position
        n = self.config.substeps
        velocity = (dx, dy)
        for _ in range(n):
            self.body.velocity = velocity  # re-applied each substep: contacts may have changed it
            self.space.step(1.0 / n)
        # One still step lets the solver push out the overlap the moving steps left (up to 6 cm without it).
        self.body.velocity = (0.0, 0.0)
        self.space.step(1.0 / n)
        self.body.velocity = (0.0, 0.0)
        after = self.body.position
        self._keep(after)
        moved = math.sqrt((after.x - before.x) ** 2 + (after.y - before.y) ** 2)  # Vec2d.length, term for term
        return moved < self.config.collision_fraction * math.hypot(dx, dy)
