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

Mask = Callable[[np.ndarray, np.ndarray], np.ndarray]
Layers = Callable[[np.ndarray, np.ndarray], list[tuple[np.ndarray, tuple[int, int, int] | None]]]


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
        self.floor_shape = (math.ceil((y1 - y0) / texel) + 1, math.ceil((x1 - x0) / texel) + 1)
        self.floor_origin = (x0, y0)
        store = tx.shared_store(cfg.camera.shade_levels)
        self.store = store
        # Each texture is a function of its key alone (made once per process); the round draws the keys.
        draw = [int(rng.integers(n)) for n in (len(tx.FLOOR_COLOURS), tx.FLOOR_STYLES, tx.VARIANTS,
                                               len(tx.WALL_COLOURS), tx.WALL_STYLES, tx.VARIANTS,
                                               len(tx.CEILING_COLOURS), tx.VARIANTS)]  # fmt: skip
        self.floor_key = ("floor", *draw[0:3])
        floor = store.add(self.floor_key)
        wall = store.add(("wall", *draw[3:6]))
        ceiling = store.add(("ceiling", *draw[6:8]))
        self.paint_colours: dict[tuple[int, int, int], int] = {}  # paint colour -> id in `paint`

        light = cfg.lighting
        self.ambient = float(rng.uniform(light.ambient_min, light.ambient_max))
        sun = rng.uniform(0, 2 * math.pi)
        towards = np.array([math.cos(sun), math.sin(sun)])
        facing = np.clip(room.inward_normals @ towards, 0.0, 1.0)
        wall_brightness = self.ambient + (1 - self.ambient) * facing
        wall_brightness[1::2] *= 0.92  # neighbouring walls of the same light differ a little, as corners do
        self.attenuation = float(rng.uniform(light.attenuation_min, light.attenuation_max))
        self.scene = Scene(
            walls=room.walls.astype(np.float32),
            wall_offsets=np.full(len(room.walls), wall.offset, dtype=np.int32),
            wall_brightness=wall_brightness.astype(np.float32),
            wall_texture_size=wall.width,
            floor=floor,
            floor_origin=self.floor_origin,
            floor_texel=texel,
            floor_brightness=self.ambient + (1 - self.ambient) * 0.55,
            ceiling=ceiling,
            ceiling_brightness=self.ambient + (1 - self.ambient) * 0.4,
            attenuation=self.attenuation,
            store=store,
        )
        self._scene_ready = False

    def sprite_texture(self, name: str) -> tx.Texture:
        """The texture of sprite `name`: `flag`, or `trophy`/`ball`/`bottle`/`lamp`/`weight` on its pedestal."""
        if name in ("flag", "trophy", *tx.WRONG_OBJECTS):
            return self.store.add(("sprite", name))
        raise ValueError(f"unknown object {name!r}; objects are flag, trophy, {', '.join(tx.WRONG_OBJECTS)}")

    def add_object(self, name: str, position: np.ndarray, radius: float, colour: tuple[int, int, int]) -> Entity:
        """Add a sprite entity: `flag`, or `trophy`/`ball`/`bottle`/`lamp`/`weight` on its pedestal."""
        texture = self.sprite_texture(name)
        width, height = tx.FLAG_SIZE if name == "flag" else tx.PEDESTAL_SIZE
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
        self.trajectory = [self.position]  # positions are read-only arrays, replaced by each move

    # --- floor painting -------------------------------------------------------------------------------

    def _texel_window(self, region: tuple[float, float, float, float]) -> tuple[slice, slice]:
        x0, y0 = self.floor_origin
        t = self.config.room.texel
        h, w = self.floor_shape
        c0, c1 = max(0, int((region[0] - x0) / t)), min(w, (math.ceil((region[2] - x0) / t)) + 1)
        r0, r1 = max(0, int((region[1] - y0) / t)), min(h, (math.ceil((region[3] - y0) / t)) + 1)
        return slice(r0, r1), slice(c0, c1)

    def paint_floor(
        self, region: tuple[float, float, float, float], mask: Mask, colour: tuple[int, int, int] | None
    ) -> None:
        """Paint `colour` within `region` (x0, y0, x1, y1 in metres) where `mask(xs, ys)` is true of a floor
        texel's centre (xs a row, ys a column of coordinates: broadcast them); `colour=None` erases paint."""
        self.paint_layers(region, lambda xs, ys: [(mask(xs, ys), colour)])

    def paint_layers(self, region: tuple[float, float, float, float], layers: Layers) -> None:
        """Paint within `region` the `(mask, colour)` pairs of `layers(xs, ys)`, in order (later ones over
        earlier ones); one coordinate grid serves them all."""
        rows, cols = self._texel_window(region)
        x0, y0 = self.floor_origin
        t = self.config.room.texel
        ys, xs = np.ogrid[rows, cols]
        window = None
        for mask, colour in layers(x0 + (xs + 0.5) * t, y0 + (ys + 0.5) * t):
            value = self._paint_value(colour)
            window = self.scene.paint[rows, cols] if window is None else window
            window[np.broadcast_to(mask, window.shape)] = value

    def _paint_value(self, colour: tuple[int, int, int] | None) -> int:
        """The id of `colour` in the round's paint map (0: bare floor), making the map and its texture."""
        scene = self.scene
        if scene.paint is None:
            scene.paint = np.zeros(self.floor_shape, dtype=np.uint8)
            scene.paint_offsets = np.full(256, scene.floor.offset, dtype=np.int32)
            self._scene_ready = False
        value = 0
        if colour is not None:
            colour = tuple(int(c) for c in colour)
            value = self.paint_colours.get(colour, 0)
            if not value:
                if len(self.paint_colours) == 255:
                    raise ValueError("a round can use at most 255 paint colours")
                texture = self.store.add(("paint", colour))
                value = self.paint_colours[colour] = len(self.paint_colours) + 1
                scene.paint_offsets[value] = texture.offset
        return value

    def floor_rgb(self) -> np.ndarray:
        """The floor of the room's bounding box as an (rows, cols, 3) RGB image, one pixel a texel (row 0 at y0)."""
        h, w = self.floor_shape
        tile = self.store.rgb(self.floor_key)
        m = tile.shape[0] - 1
        ys, xs = np.ogrid[0:h, 0:w]
        ys, xs = ys & m, xs & m
        image = tile[ys, xs]
        paint = self.scene.paint
        if paint is not None:
            for colour, value in self.paint_colours.items():
                where = paint == value
                image[where] = self.store.rgb(("paint", colour))[np.broadcast_to(ys, (h, w))[where],
                                                                 np.broadcast_to(xs, (h, w))[where]]  # fmt: skip
        return image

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
            self.trajectory.append(self.position)
        else:
            raise ValueError(f"unknown action id {action}")
        return collided

    def prepare(self) -> None:
        """Hand the scene to the renderer if it is new or its floor was first painted since. `render()` calls
        it; call it before using `renderer` directly."""
        if not self._scene_ready:
            self.renderer.set_scene(self.scene)
            self._scene_ready = True

    def render(self, out: np.ndarray | None = None) -> np.ndarray:
        """The agent's first-person frame, (H, W, 3) uint8; written into `out` when given (see `Renderer.render`)."""
        self.prepare()
        x, y = self.position
        return self.renderer.render(float(x), float(y), self.heading, self.sprites, out=out)

    def visible(self, point: np.ndarray, half_width: float, on_floor: bool = False, min_rows: float = 1.0) -> bool:
        """Whether something of this half width at `point` shows in the current frame (walls occlude it).

        Floor marks must also span at least `min_rows` pixel rows of the frame (one: the teachers' rule):
        that limits how far away a disk can be seen, and a mark wholly nearer than the camera's nearest
        visible floor (under the frame's bottom edge) is not seen at all.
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
        if on_floor:
            renderer = self.renderer
            eye_f = float(renderer.eye * renderer.focal)
            bottom = renderer.height - renderer.horizon  # rows from the horizon to the frame's bottom edge
            far_row = eye_f / (z + half_width)
            near_row = bottom if z <= half_width else min(bottom, eye_f / (z - half_width))
            if near_row - far_row < min_rows:
                return False
        return not bool(segments_cross(p, point, self.room.walls).any())

    # --- top-down view --------------------------------------------------------------------------------

    def render_top(self, size: int = 256, trajectory: bool = True) -> np.ndarray:
        """A top-down (size, size, 3) image: floor, walls, objects, the agent, its view and path.

        The room is scaled to fit and centred; the margin is padded (never cropped), so every round of every
        task gives the same shape for a given `size` (video recorders and frame stacks rely on it).
        """
        x0, y0, x1, y1 = self.room.bounds
        scale = (size - 8) / max(x1 - x0, y1 - y0)
        fw, fh = max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale))
        left, top = (size - fw) // 2, (size - fh) // 2

        def to_px(points: np.ndarray) -> np.ndarray:
            points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
            return np.stack([(points[:, 0] - x0) * scale + left, top + fh - (points[:, 1] - y0) * scale], axis=1)

        image = np.full((size, size, 3), 30, dtype=np.uint8)
        floor = cv2.resize(self.floor_rgb(), (fw, fh), interpolation=cv2.INTER_AREA)[::-1]
        inside = np.zeros((size, size), dtype=np.uint8)
        polygon = np.round(to_px(self.room.polygon)).astype(np.int32)
        cv2.fillPoly(inside, [polygon], 1)
        padded = np.zeros_like(image)
        padded[top : top + fh, left : left + fw] = floor
        image[inside.astype(bool)] = padded[inside.astype(bool)]
        cv2.polylines(image, [polygon], True, (230, 230, 230), 2)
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
