"""The first-person renderer: walls by ray casting, floor and ceiling by floor casting, sprites by depth test.

Every pixel becomes one integer index into the round's `TextureStore` (`kernels.index_image`: the cast of
every column, then walls, floor, paint and ceiling per pixel; `kernels.draw_sprite` per sprite in view), and
`kernels.gather_rgb` turns the indices into RGB bytes. The per-pixel loops are compiled (numba) and compute
exactly the float32 operations of `raycast_reference`, the numpy formulation the golden frames were made
with. Python here only prepares per-scene tables and places the sprites: ~20-30 µs a 120×90 frame.

Conventions: heading θ is counter-clockwise from +x; the camera looks along (cos θ, sin θ); screen
column 0 is the left edge; the ray of each column has forward component 1, so ray parameters are
perpendicular depths and there is no fish-eye.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulator_server import kernels
from simulator_server.config import CameraConfig
from simulator_server.textures import Texture, TextureStore


@dataclass
class Sprite:
    """A billboard standing on the floor: centre (x, y), half width, bottom and top heights (m)."""

    x: float
    y: float
    half_width: float
    z0: float
    z1: float
    texture: Texture
    brightness: float = 1.0


@dataclass
class Scene:
    """What the renderer needs of a round; built by the world at reset.

    The floor is a periodic tile (`floor`, TILE x TILE texels of `floor_texel` metres) with paint over it:
    `paint` holds, per floor texel of the room's bounding box from `floor_origin`, 0 for bare floor or the
    id of a paint tile; `paint_offsets[id]` is that tile's store offset (`paint_offsets[0]` the floor's).
    `paint` is None in rounds without floor marks, which then skip its lookup.
    """

    walls: np.ndarray  # (S, 4) float32
    wall_offsets: np.ndarray  # (S,) int32: store offset of each wall's texture (the store fits int32)
    wall_brightness: np.ndarray  # (S,) float32: directional shade of each wall
    wall_texture_size: int  # all wall textures are square, this many texels a side
    floor: Texture
    floor_origin: tuple[float, float]
    floor_texel: float
    floor_brightness: float
    ceiling: Texture
    ceiling_brightness: float
    attenuation: float  # brightness = base / (1 + attenuation * distance)
    store: TextureStore
    paint: np.ndarray | None = None  # (rows, cols) uint8
    paint_offsets: np.ndarray | None = None  # (256,) int32


class Renderer:
    """Renders (H, W, 3) uint8 frames of a `Scene` from a pose, with the camera of `CameraConfig`.

    Row i's centre lies r_i = i + 0.5 - horizon rows below the horizon (negative above it). A floor pixel
    sees the floor at perpendicular distance eye * f / r_i, a ceiling pixel the ceiling at
    (wall_height - eye) * f / -r_i, a wall at depth d covers the rows with -(wall_height - eye) * f / d <=
    r_i < eye * f / d. Rows, not pixels, carry every distance, so a frame needs no per-pixel division.
    """

    def __init__(self, camera: CameraConfig, wall_height: float) -> None:
        if not 0 < camera.eye_height < wall_height:
            raise ValueError(f"eye_height must be in (0, {wall_height}) m (the wall height), got {camera.eye_height}")
        self.camera = camera
        self.width, self.height = camera.width, camera.height
        self.focal = np.float32(camera.focal)
        self.eye = np.float32(camera.eye_height)
        self.wall_height = np.float32(wall_height)
        half_tan = (camera.width / 2) / camera.focal
        self.column_offsets = (((2 * np.arange(self.width) + 1) / self.width - 1) * half_tan).astype(np.float32)
        self.horizon = float(camera.horizon)
        rows = (np.arange(self.height, dtype=np.float64) + 0.5 - self.horizon).astype(np.float32)
        self.rows = rows
        # Rows [0, split) look above the horizon (ceiling), rows [split, H) below it (floor).
        self.split = int(np.clip(np.searchsorted(rows, 0.0, side="right"), 0, self.height))
        f = float(self.focal)
        below = np.maximum(rows[self.split :].astype(np.float64), 1e-3)
        above = np.maximum(-rows[: self.split].astype(np.float64), 1e-3)
        self.floor_distance = np.minimum(float(self.eye) * f / below, 1e4).astype(np.float32)[:, None]
        self.ceiling_distance = np.minimum((wall_height - float(self.eye)) * f / above, 1e4).astype(np.float32)[:, None]
        self.centres_x = np.arange(self.width, dtype=np.float32) + np.float32(0.5)
        self.centres_y = np.arange(self.height, dtype=np.float32) + np.float32(0.5)
        self.scene: Scene | None = None
        self.pose = np.zeros(8, dtype=np.float32)  # kernels.index_image's pose vector, filled per frame

    def set_scene(self, scene: Scene) -> None:
        """Use `scene` for the following frames; precomputes what depends on the scene but not the pose."""
        self.scene = scene
        store = scene.store
        tile = scene.floor.width
        if scene.ceiling.width != tile or tile & (tile - 1):
            raise ValueError(f"floor and ceiling tiles must be one power-of-two size: {tile}, {scene.ceiling.width}")
        self.tile_mask = np.int32(tile - 1)
        self.tile_shift = np.int32(tile.bit_length() - 1)
        fd, cd = self.floor_distance[:, 0], self.ceiling_distance[:, 0]
        floor_level = store.level(scene.floor_brightness / (1 + scene.attenuation * fd))
        ceiling_level = store.level(scene.ceiling_brightness / (1 + scene.attenuation * cd))
        # With paint, the floor tile's offset comes per pixel from `paint_offsets`; without, it is in the row base.
        floor_base = 0 if scene.paint is not None else scene.floor.offset
        # Ceiling rows [0, split) and floor rows [split, H) share one set of per-row tables: the distance in
        # texels (the ceiling tile has texels twice the floor's) and the store offset of the row's light level.
        scale = np.float32(1.0 / scene.floor_texel)
        self.floor_scale = scale
        self.row_texels = np.concatenate(
            [self.ceiling_distance * (scale / np.float32(2)), self.floor_distance * scale]
        ).astype(np.float32)[:, 0]
        row_base = np.concatenate(
            [scene.ceiling.offset + ceiling_level * scene.ceiling.size, floor_base + floor_level * scene.floor.size]
        ).astype(np.int32)
        self.row_base = row_base
        size = scene.wall_texture_size
        self.rows_by_size = self.rows * np.float32(size / (float(self.focal) * float(self.wall_height)))
        self.wall_row_offset = np.float32((float(self.wall_height) - float(self.eye)) * size / float(self.wall_height))
        walls = scene.walls.astype(np.float32)
        self.wall_a = np.ascontiguousarray(walls[:, :2])
        self.wall_e = np.ascontiguousarray(walls[:, 2:] - walls[:, :2])
        self.wall_length = np.linalg.norm(self.wall_e, axis=1).astype(np.float32)
        self.wall_texels_per_m = np.float32(scene.wall_texture_size / float(self.wall_height))
        paint = scene.paint if scene.paint is not None else np.zeros((0, 1), dtype=np.uint8)
        paint_offsets = scene.paint_offsets if scene.paint_offsets is not None else np.zeros(256, dtype=np.int32)
        # the kernel reads these arrays themselves (views, no copies), so paint laid during a round shows
        if paint.dtype != np.uint8 or not paint.flags.c_contiguous:
            raise ValueError("a scene's paint map must be a C-contiguous uint8 array")
        if paint_offsets.dtype != np.int32 or not paint_offsets.flags.c_contiguous:
            raise ValueError("a scene's paint offsets must be a C-contiguous int32 array")
        params = (scene.attenuation, store.levels, self.wall_texels_per_m, self.wall_row_offset, size)
        # the arguments of kernels.index_image after the pose and column offsets, in its order
        self.kernel_tables = (
            self.wall_a,
            self.wall_e,
            self.wall_length,
            np.ascontiguousarray(scene.wall_offsets, dtype=np.int32),
            np.ascontiguousarray(scene.wall_brightness, dtype=np.float32),
            self.rows_by_size,
            self.row_texels,
            self.row_base,
            paint.reshape(-1),
            int(paint.shape[1]),
            paint_offsets,
            np.array(params, dtype=np.float32),
            self.split,
            int(self.tile_mask),
            int(self.tile_shift),
        )

    def index_image(self, x: float, y: float, heading: float, sprites: list[Sprite]) -> tuple[np.ndarray, np.ndarray]:
        """The (H, W) int32 store indices of a frame, and the (W,) float32 per-column wall depth (≤ 1e4 m)."""
        scene = self.scene
        assert scene is not None, "set_scene first"
        c, s = np.cos(heading), np.sin(heading)
        fo_x, fo_y = scene.floor_origin
        pose = self.pose
        # the floor camera as numpy rounds it: the offset to float32 first, then the float32 product
        pose[:] = (c, s, -c, x, y, np.float32(x - fo_x) * self.floor_scale, np.float32(y - fo_y) * self.floor_scale, 0)
        index = np.empty((self.height, self.width), dtype=np.int32)
        depth = np.empty(self.width, dtype=np.float32)
        kernels.index_image(index, depth, pose, self.column_offsets, *self.kernel_tables)
        if sprites:
            self._draw_sprites(index, depth, x, y, heading, sprites)
        return index, depth

    def place_sprites(
        self, x: float, y: float, heading: float, sprites: list[Sprite]
    ) -> list[tuple[Texture, np.ndarray, np.ndarray, int]]:
        """Where each sprite in view lands on screen, far to near: (texture, box, placement, store base).

        box: first column, end column, first row, end row (int64, clipped to the frame); placement: left
        edge, texels per column, top edge, texels per row and depth (float64); base: the store offset of the
        texture at the sprite's light level. What `kernels.draw_sprite` takes.
        """
        scene = self.scene
        assert scene is not None
        c, s = np.cos(heading), np.sin(heading)
        f = float(self.focal)
        w, h = self.width, self.height
        near = []
        for sp in sprites:
            vx, vy = sp.x - x, sp.y - y
            z = vx * c + vy * s
            if z < 0.05:
                continue
            lateral = vx * s - vy * c  # positive to the right
            centre = w / 2 + f * lateral / z
            half = f * sp.half_width / z
            if centre + half < 0 or centre - half > w:
                continue
            near.append((z, centre, half, sp))
        near.sort(key=lambda item: -item[0])  # far to near
        eye = float(self.eye)
        horizon = self.horizon
        store = scene.store
        placed = []
        for z, centre, half, sp in near:
            tex = sp.texture
            left = centre - half
            c0, c1 = max(0, int(np.ceil(left - 0.5))), min(w, int(np.ceil(centre + half - 0.5)))
            top = horizon - f * (sp.z1 - eye) / z
            bottom = horizon - f * (sp.z0 - eye) / z
            r0, r1 = max(0, int(np.ceil(top - 0.5))), min(h, int(np.ceil(bottom - 0.5)))
            if c0 >= c1 or r0 >= r1:
                continue
            assert tex.alpha is not None, "a sprite's texture has an alpha mask"
            level = store.level_of(sp.brightness / (1 + scene.attenuation * z))
            box = np.array((c0, c1, r0, r1), dtype=np.int64)
            place = np.array((left, tex.width / (2 * half), top, tex.height / (bottom - top), z), dtype=np.float64)
            placed.append((tex, box, place, tex.offset + level * tex.size))
        return placed

    def _draw_sprites(
        self, index: np.ndarray, depth: np.ndarray, x: float, y: float, heading: float, sprites: list[Sprite]
    ) -> None:
        for tex, box, place, base in self.place_sprites(x, y, heading, sprites):
            kernels.draw_sprite(index, depth, tex.alpha, box, place, base)

    def render(
        self, x: float, y: float, heading: float, sprites: list[Sprite], out: np.ndarray | None = None
    ) -> np.ndarray:
        """The (H, W, 3) uint8 frame, written into `out` when given (C-contiguous, that shape), else a new array."""
        assert self.scene is not None
        if out is None:
            out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        elif out.shape != (self.height, self.width, 3) or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous ({self.height}, {self.width}, 3) uint8 array")
        index, _ = self.index_image(x, y, heading, sprites)
        kernels.gather_rgb(self.scene.store.data, index, out)
        return out
