"""Every number of the world, in one place. Metres and seconds; angles in degrees here, radians in code."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

ACTIONS = ("forward", "backward", "turn_left", "turn_right")
"""Action ids are indices into this tuple (Gymnasium's `Discrete(4)`); on the wire actions travel by name."""
FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT = range(4)


@dataclass(frozen=True)
class CameraConfig:
    """The first-person camera: a pinhole at the agent's centre, eye at half the wall height."""

    width: int = 120
    height: int = 90
    fov_deg: float = 60.0  # horizontal; the vertical follows from square pixels
    shade_levels: int = 12  # textures are pre-shaded into this many light levels

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)


@dataclass(frozen=True)
class AgentConfig:
    """The agent's body and actions."""

    radius: float = 0.25
    step: float = 0.10  # metres per forward/backward
    turn_deg: float = 3.0  # degrees per turn


@dataclass(frozen=True)
class PhysicsConfig:
    """pymunk settings that keep the agent inside the room (see DESIGN.md: thick walls, low slop)."""

    wall_radius: float = 0.2
    collision_slop: float = 0.01
    substeps: int = 2
    collision_fraction: float = 0.9  # a move shorter than this fraction of the step counts as a collision


@dataclass(frozen=True)
class RoomConfig:
    """Randomised rooms: rectangles, or L-shapes cut from one."""

    min_side: float = 6.0
    max_side: float = 20.0
    l_shape_probability: float = 0.3
    min_arm: float = 3.0  # narrowest arm of an L-room
    wall_height: float = 2.5
    texel: float = 0.05  # metres per floor texel


@dataclass(frozen=True)
class LightingConfig:
    """Per-round lighting: ambient level, a directional shade per wall orientation, distance fall-off."""

    ambient_min: float = 0.45
    ambient_max: float = 0.7
    attenuation_min: float = 0.01  # brightness = 1 / (1 + k * distance)
    attenuation_max: float = 0.05


@dataclass(frozen=True)
class RewardConfig:
    """Rewards of every task."""

    success: float = 1.0
    failure: float = -1.0
    collision: float = -0.05
    disk: float = 1.0


@dataclass(frozen=True)
class TeacherConfig:
    """The teachers' steering rule and planning margins."""

    angle_tolerance_deg: float = 3.0  # turn while the angle to the waypoint is at least this
    clearance: float = 0.12  # kept between the agent's body and walls or obstacles when planning
    line_lookahead: float = 0.5  # pure-pursuit distance along the band of follow_line
    explore_after_turns: int = 120  # a full turn of search without a target: walk somewhere new


@dataclass(frozen=True)
class TaskConfig:
    """Per-task sizes and time limits (frames). Limits come from `simulator-server time-limits`."""

    reach: float = 0.25  # gap between the agent's body and an object that counts as reaching it
    time_limits: dict[str, int] = field(
        default_factory=lambda: {"reach_flag": 450, "follow_line": 250, "reach_correct_object": 450, "eat_disks": 500}
    )
    band_width: float = 1.0
    band_segment_min: float = 2.5
    band_segment_max: float = 6.0
    disk_radius: float = 0.75
    disk_count: int = 3
    disk_room_min_side: float = 20.0
    disk_room_max_side: float = 30.0
    pedestal_radius: float = 0.3
    min_target_distance: float = 2.0  # between the agent's start and the target


@dataclass(frozen=True)
class WorldConfig:
    """Everything configurable about a world; `replace_nested(cfg, camera={"width": 160})` makes variants."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    room: RoomConfig = field(default_factory=RoomConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    task: TaskConfig = field(default_factory=TaskConfig)


def replace_nested(config: WorldConfig, **sections: dict[str, Any]) -> WorldConfig:
    """A copy of `config` with some fields of some sections replaced; unknown names are a clear error."""
    changes = {}
    for name, values in sections.items():
        if not hasattr(config, name):
            raise ValueError(f"unknown config section {name!r}")
        changes[name] = replace(getattr(config, name), **values)
    return replace(config, **changes)
