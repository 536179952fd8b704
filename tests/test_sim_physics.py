"""Physics: the agent never ends up inside or beyond a wall, whatever it does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator_server.config import ACTIONS, BACKWARD, FORWARD, RoomConfig, WorldConfig
from simulator_server.physics import Physics
from simulator_server.rooms import Room, make_room, room_from_polygon

AGENT = WorldConfig().agent
PHYS = WorldConfig().physics
TOLERANCE = 0.03  # the solver's slop, and a little


def inside(room: Room, p: np.ndarray) -> bool:
    return bool(room.clearance(p)[0] >= AGENT.radius - TOLERANCE)


@pytest.mark.parametrize("seed", range(6))
def test_thousands_of_random_moves_stay_inside(seed: int) -> None:
    rng = np.random.default_rng(seed)
    room = make_room(rng, RoomConfig(l_shape_probability=1.0 if seed % 2 else 0.0, min_side=6, max_side=8))
    physics = Physics(room, AGENT, PHYS, room.sample_point(rng, margin=0.5))
    heading = 0.0
    for _ in range(3000):
        a = rng.integers(4)
        if a >= 2:
            heading += math.radians(30) * (1 if a == 2 else -1)
        else:
            sign = 1 if a == FORWARD else -1
            physics.move(sign * 0.1 * math.cos(heading), sign * 0.1 * math.sin(heading))
        assert inside(room, physics.position), physics.position


@pytest.mark.parametrize("angle_deg", [0, 1, 5, 30, 45, 60, 85, 89, 90])
def test_walls_hit_head_on_and_grazing_hold_and_report_collisions(angle_deg: float) -> None:
    room = room_from_polygon(np.array([[0, 0], [6, 0], [6, 6], [0, 6]], dtype=float))
    physics = Physics(room, AGENT, PHYS, np.array([3.0, 3.0]))
    a = math.radians(angle_deg)
    collided = 0
    for _ in range(400):
        collided += physics.move(0.1 * math.cos(a), 0.1 * math.sin(a))
        assert inside(room, physics.position)
    assert collided > 0
    if 5 <= angle_deg <= 85:
        # sliding along the wall (friction-free) reaches the corner
        assert physics.position[0] > 6 - AGENT.radius - 0.05 and physics.position[1] > 6 - AGENT.radius - 0.05


def test_l_room_reflex_corner_holds_when_pushed_into() -> None:
    room = room_from_polygon(np.array([[0, 0], [8, 0], [8, 4], [4, 4], [4, 8], [0, 8]], dtype=float))
    assert len(room.reflex) == 1
    for target_angle in np.linspace(0, 2 * np.pi, 24, endpoint=False):
        start = np.array([4, 4]) + 1.5 * np.array([math.cos(target_angle), math.sin(target_angle)])
        if room.clearance(start)[0] < 0.5:
            continue
        physics = Physics(room, AGENT, PHYS, start)
        for _ in range(100):
            d = np.array([4.0, 4.0]) + 0.0 - physics.position
            d = d / max(np.linalg.norm(d), 1e-9) * 0.1
            physics.move(*d)
            assert inside(room, physics.position)
        for _ in range(50):
            physics.move(0.0, -0.1) if physics.position[1] > 4 else physics.move(-0.1, 0.0)
            assert inside(room, physics.position)


def test_backward_moves_too() -> None:
    """The backward action, driven through the environment as an agent sends it, walks the agent back along
    its heading until the wall behind stops it."""
    from simulator_server.env import NavigationEnv

    env = NavigationEnv("reach_flag")
    _, info = env.reset(seed=3)
    start = info["pose"]
    assert ACTIONS[BACKWARD] == "backward"
    _, _, _, _, info = env.step(BACKWARD)
    pose = info["pose"]
    heading = math.radians(start["heading_deg"])
    moved = np.array([pose["x"] - start["x"], pose["y"] - start["y"]])
    assert pose["heading_deg"] == start["heading_deg"]
    assert moved @ np.array([math.cos(heading), math.sin(heading)]) == pytest.approx(-AGENT.step, abs=1e-3)
    room = room_from_polygon(np.array([[0, 0], [6, 0], [6, 6], [0, 6]], dtype=float))
    physics = Physics(room, AGENT, PHYS, np.array([3.0, 3.0]))
    for _ in range(100):
        physics.move(-0.1, 0.0)
    assert abs(physics.position[0] - AGENT.radius) < 0.05
