"""The core world every task builds on: a room, its textures and lighting, physics, the camera, objects.

A task's `generate()` calls `build()` with a room, adds sprites and pillars, paints the floor and places
the agent; everything else (moving, rendering, visibility, the top-down view) lives here once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from simulator_server import textures as tx
from simulator_server.config import BACKWARD, FORWARD, TURN_LEFT, TURN_RIGHT, WorldConfig
from simulator_server.geometry import segments_cross
from simulator_server.physics import Physics
from simulator_server.raycast import Renderer, Scene, Sprite
from simulator_server.rooms import Room

Painter = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(eq=False)
class Entity:
    """A thing in the world: drawn as `sprite` (if any), shown on the top-down view in `colour`."""

    name: str
    position: np.ndarray
    radius: float
    colour: tuple[int, int, int]
    sprite: Sprite | None = None


class World:
    """One round's world. Build it with `build()` and `place_agent()`, then `act()` and `render()`."""

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.renderer = Renderer(config.camera, config.room.wall_height)
        self.tan_half_fov = math.tan(math.radians(config.camera.fov_deg) / 2)
        self.entities: list[Entity] = []
        self.sprites: list[Sprite] = []

    # --- building a round -----------------------------------------------------------------------------

    def build(self, rng: np.random.Generator, room: Room) -> None:
        """Palette, textures, lighting and the renderer's scene for `room`. Call first in `generate()`."""
        cfg = self.config
        self.room = room
        self.entities = []
        self.sprites = []
        x0, y0, x1, y1 = room.bounds
        texel = cfg.room.texel
        shape = (math.ceil((y1 - y0) / texel) + 1, math.ceil((x1 - x0) / texel) + 1)
        self.floor_origin = (x0, y0)
        self.floor_base = tx.floor_texture(rng, tx.FLOOR_COLOURS[rng.integers(len(tx.FLOOR_COLOURS))], shape, 10)
        self.floor_rgb = self.floor_base.copy()
        store = tx.TextureStore(cfg.camera.shade_levels)
        wall_colour = tx.WALL_COLOURS[rng.integers(len(tx.WALL_COLOURS))]
        wall_textures = [store.add(tx.wall_texture(rng, wall_colour * k)) for k in (1.0, 0.92)]
        ceiling = store.add(tx.ceiling_texture(rng, tx.CEILING_COLOURS[rng.integers(len(tx.CEILING_COLOURS))]))
        self.sprite_textures = {
            "flag": store.add(tx.flag_sprite()),
            "pedestal": store.add(tx.pedestal_sprite()),
            **{kind: store.add(tx.on_pedestal(kind)) for kind in ("trophy", *tx.WRONG_OBJECTS)},
        }
        self.floor_texture = store.add(self.floor_rgb)
        store.build()
        self.store = store

        light = cfg.lighting
        self.ambient = float(rng.uniform(light.ambient_min, light.ambient_max))
        sun = rng.uniform(0, 2 * math.pi)
        towards = np.array([math.cos(sun), math.sin(sun)])
        facing = np.clip(room.inward_normals @ towards, 0.0, 1.0)
        wall_brightness = (self.ambient + (1 - self.ambient) * facing).astype(np.float32)
        self.attenuation = float(rng.uniform(light.attenuation_min, light.attenuation_max))
        self.scene = Scene(
            walls=room.walls.astype(np.float32),
            wall_offsets=np.array([wall_textures[i % 2].offset for i in range(len(room.walls))], dtype=np.int32),
            wall_brightness=wall_brightness,
            wall_texture_size=wall_textures[0].width,
            floor=self.floor_texture,
            floor_origin=self.floor_origin,
            floor_texel=texel,
            floor_brightness=self.ambient + (1 - self.ambient) * 0.55,
            ceiling=ceiling,
            ceiling_brightness=self.ambient + (1 - self.ambient) * 0.4,
            attenuation=self.attenuation,
            store=store,
        )
        self.renderer.set_scene(self.scene)

    def add_object(self, name: str, position: np.ndarray, radius: float, colour: tuple[int, int, int]) -> Entity:
        """Add a sprite entity: `flag`, or `trophy`/`ball`/`bottle`/`lamp`/`weight` on its pedestal."""
        texture = self.sprite_textures[name]
        # the objects stand on pedestals (textures.on_pedestal): 0.6 m wide, 1.3 m tall
        width = 0.5 if name == "flag" else 0.6
        height = 1.6 if name == "flag" else 1.3
        brightness = self.ambient + (1 - self.ambient) * 0.75
        sprite = Sprite(float(position[0]), float(position[1]), width / 2, 0.0, height, texture, brightness)
        entity = Entity(name, np.asarray(position, dtype=np.float64), radius, colour, sprite)
        self.entities.append(entity)
        self.sprites.append(sprite)
        return entity

    def remove(self, entity: Entity) -> None:
        """Take an entity (and its sprite) out of the world."""
        self.entities.remove(entity)
        if entity.sprite is not None:
            self.sprites.remove(entity.sprite)

    def place_agent(self, position: np.ndarray, heading: float, pillars: list[tuple[np.ndarray, float]] = ()) -> None:
        """Create the physics with the agent at `position` facing `heading`, and static `pillars`."""
        self.physics = Physics(self.room, self.config.agent, self.config.physics, position)
        for centre, radius in pillars:
            self.physics.add_pillar(centre, radius)
        self.heading = float(heading)
        self.trajectory = [self.position.copy()]

    # --- floor painting -------------------------------------------------------------------------------

    def _texel_window(self, region: tuple[float, float, float, float]) -> tuple[slice, slice]:
        x0, y0 = self.floor_origin
        t = self.config.room.texel
        h, w = self.floor_rgb.shape[:2]
        c0, c1 = max(0, int((region[0] - x0) / t)), min(w, (math.ceil((region[2] - x0) / t)) + 1)
        r0, r1 = max(0, int((region[1] - y0) / t)), min(h, (math.ceil((region[3] - y0) / t)) + 1)
        return slice(r0, r1), slice(c0, c1)

    def paint_floor(self, region: tuple[float, float, float, float], painter: Painter) -> None:
        """Paint within `region` (x0, y0, x1, y1 in metres): `painter(xs, ys) -> (mask, rgb)` per texel centre."""
        rows, cols = self._texel_window(region)
        x0, y0 = self.floor_origin
        t = self.config.room.texel
        ys, xs = np.mgrid[rows, cols].astype(np.float64)
        mask, rgb = painter(x0 + (xs + 0.5) * t, y0 + (ys + 0.5) * t)
        window = self.floor_rgb[rows, cols]
        window[mask] = np.broadcast_to(np.asarray(rgb, dtype=np.float32), (*mask.shape, 3))[mask].astype(np.uint8)
        self.store.update(self.floor_texture, self.floor_rgb, rows, cols)

    def restore_floor(self, region: tuple[float, float, float, float]) -> None:
        """Undo painting within `region`."""
        rows, cols = self._texel_window(region)
        self.floor_rgb[rows, cols] = self.floor_base[rows, cols]
        self.store.update(self.floor_texture, self.floor_rgb, rows, cols)

    # --- acting and seeing ----------------------------------------------------------------------------

    @property
    def position(self) -> np.ndarray:
        """The agent's centre (m)."""
        return self.physics.position

    def act(self, action: int) -> bool:
        """Perform one action; True if a wall or obstacle stopped (part of) a move."""
        agent = self.config.agent
        collided = False
        if action == TURN_LEFT:
            self.heading = (self.heading + math.radians(agent.turn_deg)) % (2 * math.pi)
        elif action == TURN_RIGHT:
            self.heading = (self.heading - math.radians(agent.turn_deg)) % (2 * math.pi)
        elif action in (FORWARD, BACKWARD):
            sign = 1.0 if action == FORWARD else -1.0
            collided = self.physics.move(
                sign * agent.step * math.cos(self.heading), sign * agent.step * math.sin(self.heading)
            )
            self.trajectory.append(self.position.copy())
        else:
            raise ValueError(f"unknown action id {action}")
        return collided

    def render(self) -> np.ndarray:
        """The agent's first-person frame, (H, W, 3) uint8."""
        x, y = self.position
        return self.renderer.render(float(x), float(y), self.heading, self.sprites)

    def visible(self, point: np.ndarray, half_width: float, on_floor: bool = False) -> bool:
        """Whether something of this half width at `point` shows in the current frame (walls occlude it).

        Floor marks must also span at least one pixel row, which limits how far away a disk can be seen.
        """
        p = self.position
        v = np.asarray(point, dtype=np.float64) - p
        c, s = math.cos(self.heading), math.sin(self.heading)
        z = v[0] * c + v[1] * s
        if z <= 0.05:
            return False
        lateral = v[0] * s - v[1] * c
        if abs(lateral) - half_width > z * self.tan_half_fov:
            return False
        if on_floor and z > half_width:
            eye_f = self.renderer.eye * self.renderer.focal
            if eye_f * (1 / (z - half_width) - 1 / (z + half_width)) < 1.0:
                return False
        return not bool(segments_cross(p, point, self.room.walls).any())

    # --- top-down view --------------------------------------------------------------------------------

    def render_top(self, size: int = 256, trajectory: bool = True) -> np.ndarray:
        """A top-down (size-ish × size-ish × 3) image: floor, walls, objects, the agent, its view and path."""
        x0, y0, x1, y1 = self.room.bounds
        scale = (size - 8) / max(x1 - x0, y1 - y0)
        w, h = (round((x1 - x0) * scale)) + 8, (round((y1 - y0) * scale)) + 8

        def to_px(points: np.ndarray) -> np.ndarray:
            points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
            return np.stack([(points[:, 0] - x0) * scale + 4, h - 4 - (points[:, 1] - y0) * scale], axis=1)

        image = np.full((h, w, 3), 30, dtype=np.uint8)
        floor = cv2.resize(self.floor_rgb, (w - 8, h - 8), interpolation=cv2.INTER_AREA)[::-1]
        inside = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(inside, [np.round(to_px(self.room.polygon)).astype(np.int32)], 1)
        padded = np.zeros_like(image)
        padded[4 : h - 4, 4 : w - 4] = floor
        image[inside.astype(bool)] = padded[inside.astype(bool)]
        cv2.polylines(image, [np.round(to_px(self.room.polygon)).astype(np.int32)], True, (230, 230, 230), 2)
        for entity in self.entities:
            centre = tuple(int(v) for v in np.round(to_px(entity.position)[0]))
            cv2.circle(image, centre, max(4, int(entity.radius * scale)), entity.colour, -1, cv2.LINE_AA)
        if trajectory and len(self.trajectory) > 1:
            path = np.round(to_px(np.array(self.trajectory))).astype(np.int32)
            cv2.polylines(image, [path], False, (0, 200, 255), 1, cv2.LINE_AA)
        p = self.position
        centre = tuple(int(v) for v in np.round(to_px(p)[0]))
        half = math.radians(self.config.camera.fov_deg) / 2
        for a in (self.heading - half, self.heading + half):
            tip = to_px(p + 1.5 * np.array([math.cos(a), math.sin(a)]))[0]
            cv2.line(image, centre, tuple(int(v) for v in np.round(tip)), (255, 255, 255), 1, cv2.LINE_AA)
        cv2.circle(image, centre, max(2, int(self.config.agent.radius * scale)), (40, 220, 40), -1, cv2.LINE_AA)
        return image
