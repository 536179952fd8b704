"""Every number of the world, in one place. Metres and seconds; angles in degrees here, radians in code."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

# Environments alive in a simulator server, all sessions together (about 0.6 MB each): one more is `overloaded`.
DEFAULT_MAX_ENVIRONMENTS = 2048

WORLD_VERSION = 2
"""Bumped whenever frames or rules of the world change (2: camera at 0.4 m looking 6° down, cached textures,
follow_line's visible pursuit teacher). Data sets and model files record it; training and serving refuse to
mix versions."""

ACTIONS = ("forward", "backward", "turn_left", "turn_right")
"""Action ids are indices into this tuple (Gymnasium's `Discrete(4)`); on the wire actions travel by name."""
FORWARD, BACKWARD, TURN_LEFT, TURN_RIGHT = range(4)


@dataclass(frozen=True)
class CameraConfig:
    """The first-person camera: a pinhole at the agent's centre, `eye_height` above the floor, looking
    `pitch_deg` down.

    Pitch is a vertical shear (the horizon moves up by `focal · tan(pitch)` rows), not a rotation: columns
    stay vertical lines of the world, so walls are still one ray per column and the floor distance still
    depends on the row only. Within ±10° the rows of a true pitch and of the shear differ by under a pixel
    near the horizon (where distances are decided); this is what Doom-style raycasters do to look up and down.

    With square pixels and focal length f = (W/2) / tan(fov/2), a pixel row whose centre lies r rows below
    the horizon sees the floor at distance f · eye / r and the ceiling (r < 0) at f · (wall - eye) / -r.
    At the defaults (120 × 90, fov 60°, f = 103.9 px; eye 0.4 m, pitch 6° → horizon 10.9 rows above the
    middle, at row 34.1):

    - nearest visible floor (bottom row centre, 55.4 rows below the horizon): 0.75 m ahead of the eye,
      i.e. 0.5 m ahead of the agent's body;
    - farthest visible floor: the horizon, at infinity (in practice the wall across the room);
    - vertical field of view: 18.2° above the horizon, 28.3° below it, 46.4° in all;
    - a flag 0.8 m tall 28 m away (a 20 m room's diagonal) spans rows 32.6-35.6: in view;
    - a wall's foot is in view from 0.75 m, its top (2.5 m) from 6.4 m on.

    Options measured (nearest floor in the bottom row; where a wall's top enters the frame; follow_line's
    pursuit teacher, which must steer by a point no nearer than the nearest visible floor):
    the first version's 1.25 m eye, no pitch: 2.92 m, and no pitch inside the frame brings a 1.25 m eye to
    1.0 m; 0.5 m, no pitch: 1.17 m; 0.5 m, 5°: 0.97 m, 5.8 m, but a pursuit point kept beyond 1.05 m cuts
    corners by up to 0.51-0.54 m and leaves the 1 m band (87-95 % teacher success); **0.4 m, 6°: 0.75 m,
    6.4 m**, and a pursuit point kept beyond 0.8 m cuts corners by at most 0.37 m (100 % of 200 rounds): the
    default. `horizon`, `nearest_floor` and `vertical_fov_deg` compute these for any camera.
    """

    width: int = 120
    height: int = 90
    fov_deg: float = 60.0  # horizontal; the vertical follows from square pixels
    eye_height: float = 0.4  # metres above the floor
    pitch_deg: float = 6.0  # looking down, as a vertical shear of the image
    shade_levels: int = 12  # textures are pre-shaded into this many light levels

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)

    @property
    def horizon(self) -> float:
        """The horizon's row coordinate (0 = the top edge of the frame; row i's centre is at i + 0.5)."""
        return self.height / 2 - self.focal * math.tan(math.radians(self.pitch_deg))

    @property
    def nearest_floor(self) -> float:
        """Distance ahead of the eye (m) of the floor seen by the centre of the bottom row."""
        below = self.height - 0.5 - self.horizon
        return math.inf if below <= 0 else self.focal * self.eye_height / below

    @property
    def vertical_fov_deg(self) -> tuple[float, float]:
        """Degrees of view above and below the horizon (frame edges)."""
        return (
            math.degrees(math.atan(self.horizon / self.focal)),
            math.degrees(math.atan((self.height - self.horizon) / self.focal)),
        )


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
    explore_after_turns: int = 120  # a full turn of search without a target: walk somewhere new


@dataclass(frozen=True)
class TaskConfig:
    """What all tasks share, and overrides of what each task owns.

    A task's own numbers (sizes, colours, its time limit) live in its file (`Task.Params`, `Task.time_limit`);
    `params={"follow_line": {"band_width": 1.2}}` and `time_limits={"reach_flag": 300}` override them.
    """

    reach: float = 0.25  # gap between the agent's body and an object that counts as reaching it
    min_target_distance: float = 2.0  # between the agent's start and the target
    time_limits: dict[str, int] = field(default_factory=dict)
    params: dict[str, dict[str, Any]] = field(default_factory=dict)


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


def world_description(config: WorldConfig) -> dict[str, Any]:
    """What a data set or model records of the world its frames came from: the version and the camera."""
    cam = config.camera
    return {
        "version": WORLD_VERSION,
        "camera": {"width": cam.width, "height": cam.height, "fov_deg": cam.fov_deg,
                   "eye_height": cam.eye_height, "pitch_deg": cam.pitch_deg},
    }  # fmt: skip


def replace_nested(config: WorldConfig, **sections: dict[str, Any]) -> WorldConfig:
    """A copy of `config` with some fields of some sections replaced; unknown names are a clear error."""
    changes = {}
    for name, values in sections.items():
        if not hasattr(config, name):
            raise ValueError(f"unknown config section {name!r}")
        changes[name] = replace(getattr(config, name), **values)
    return replace(config, **changes)
