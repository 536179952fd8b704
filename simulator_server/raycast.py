"""The first-person renderer: walls by ray casting, floor and ceiling by floor casting, sprites by depth test.

Every pixel becomes one integer index into the round's `TextureStore`, and one `np.take` builds the frame;
the packed uint32 texels then become (H, W, 3) bytes through overlapping 4-byte stores. No per-column
Python: a frame is a few dozen numpy calls whatever its size.

Conventions: heading θ is counter-clockwise from +x; the camera looks along (cos θ, sin θ); screen
column 0 is the left edge; the ray of each column has forward component 1, so ray parameters are
perpendicular depths and there is no fish-eye.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
        # a full image, not an (H, 1) column: a broadcast add costs twice a plain one
        self.row_base_image = np.ascontiguousarray(np.broadcast_to(row_base[:, None], (self.height, self.width)))
        size = scene.wall_texture_size
        self.rows_by_size = self.rows * np.float32(size / (float(self.focal) * float(self.wall_height)))
        self.wall_row_offset = np.float32((float(self.wall_height) - float(self.eye)) * size / float(self.wall_height))
        self.wall_size_bits = np.float32(size).view(np.uint32)
        walls = scene.walls.astype(np.float32)
        a, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
        self.wall_a, self.wall_e = a, e
        nw = len(e)
        self.wall_length = np.linalg.norm(e, axis=1).astype(np.float32)
        self.wall_texels_per_m = np.float32(scene.wall_texture_size / float(self.wall_height))
        # cast()'s (2, 2S) matrix: [e_y; -e_x] for cross(d, e), then [-(a - p)_y; (a - p)_x] for cross(a - p, d),
        # the latter written per pose as [-a_y; a_x] - [-p_y; p_x] (negation and subtraction commute exactly).
        self.cross_matrix = np.empty((2, 2 * nw), dtype=np.float32)
        self.cross_matrix[0, :nw], self.cross_matrix[1, :nw] = e[:, 1], -e[:, 0]
        self.wall_a_turned = np.stack([-a[:, 1], a[:, 0]])
        self.wall_e_rows = np.ascontiguousarray(e.T)
        self.hit_rows = np.arange(self.width) * nw  # flat offset of each column's row in (W, S) arrays

    def cast(self, x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ray directions (W, 2) and, per column, the depth, wall index and distance along that wall."""
        c, s = np.cos(heading), np.sin(heading)
        # direction of column i: forward + offset_i * right, right = (sin, -cos)
        dirs = self.column_offsets[:, None] * np.array([s, -c], dtype=np.float32)
        dirs += np.array([c, s], dtype=np.float32)
        nw = len(self.wall_e)
        m = self.cross_matrix
        pose = np.array([[-y], [x]], dtype=np.float32)
        np.subtract(self.wall_a_turned, pose, out=m[:, nw:])
        # cross(d, e) and cross(a - p, d) for all rays and walls at once, as one (W, 2) @ (2, 2S) product.
        prod = dirs @ m
        denom = prod[:, :nw]
        inv = np.float32(1.0) / np.where(denom == 0, np.float32(1e-30), denom)
        # cross(a - p, e) per wall: (a - p)_x e_y + (-(a - p)_y) e_x
        terms = m[:, nw:] * self.wall_e_rows
        t = (terms[1] + terms[0])[None, :] * inv
        u = prod[:, nw:] * inv
        miss = t <= 1e-4
        miss |= u < 0
        miss |= u > 1
        np.copyto(t, np.float32(np.inf), where=miss)
        seg = t.argmin(axis=1)
        hit = self.hit_rows + seg
        depth = t.take(hit)
        along = u.take(hit)
        along *= self.wall_length.take(seg)
        return dirs, depth, seg, along

    def index_image(self, x: float, y: float, heading: float, sprites: list[Sprite]) -> tuple[np.ndarray, np.ndarray]:
        """The (H, W) store indices of a frame, and the per-column wall depth."""
        scene = self.scene
        assert scene is not None, "set_scene first"
        dirs, depth, seg, along = self.cast(x, y, heading)
        np.minimum(depth, np.float32(1e4), out=depth)

        # walls: light level and texel column per column, texel row per pixel
        size = scene.wall_texture_size
        brightness = scene.wall_brightness.take(seg)
        brightness /= 1 + np.float32(scene.attenuation) * depth
        col_base = scene.store.level(brightness)
        col_base *= size * size
        col_base += scene.wall_offsets.take(seg)
        texel_column = (along * self.wall_texels_per_m).astype(np.int32)
        texel_column &= size - 1
        col_base += texel_column
        # The texel row as a float: rows with 0 <= t < size are the wall, the rest floor or ceiling.
        # outer products by einsum: the same float32 products as broadcasting, in about two thirds of the time
        t = np.einsum("h,w->hw", self.rows_by_size, depth)
        t += self.wall_row_offset
        # 0 <= t < size in one pass: t is never NaN or -0.0 (depths are finite, wall_row_offset > 0), and the
        # bits of non-negative floats order as the floats do, while a negative float's sign bit makes it huge
        is_wall = t.view(np.uint32) < self.wall_size_bits
        wall_index = t.astype(np.int32)
        wall_index *= size
        wall_index += col_base[None, :]

        # floor and ceiling: the world point of each pixel as a texel (x, y) of the row's grid, in one (2, H, W)
        # array; the floor rows also look up the round's paint there
        fo_x, fo_y = scene.floor_origin
        camera = np.array([[[(x - fo_x) * self.floor_scale]], [[(y - fo_y) * self.floor_scale]]], dtype=np.float32)
        texel = np.einsum("h,kw->khw", self.row_texels, np.ascontiguousarray(dirs.T))  # C order: the rest runs fast
        split = self.split
        texel[:, :split] += camera * np.float32(0.5)
        texel[:, split:] += camera
        texel = texel.astype(np.int32)
        tiled = texel & self.tile_mask
        index = tiled[1] << self.tile_shift
        index += tiled[0]
        index += self.row_base_image
        if scene.paint is not None:
            paint = scene.paint
            cell = texel[1, split:] * np.int32(paint.shape[1])
            cell += texel[0, split:]
            index[split:] += scene.paint_offsets.take(paint.take(cell, mode="clip"))
        np.copyto(index, wall_index, where=is_wall)
        if sprites:
            self._draw_sprites(index, depth, x, y, heading, sprites)
        return index, depth

    def _draw_sprites(
        self, index: np.ndarray, depth: np.ndarray, x: float, y: float, heading: float, sprites: list[Sprite]
    ) -> None:
        scene = self.scene
        assert scene is not None
        c, s = np.cos(heading), np.sin(heading)
        f = float(self.focal)
        w, h = self.width, self.height
        placed = []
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
            placed.append((z, centre, half, sp))
        placed.sort(key=lambda item: -item[0])  # far to near
        eye = float(self.eye)
        horizon = self.horizon
        store = scene.store
        for z, centre, half, sp in placed:
            tex = sp.texture
            left = centre - half
            c0, c1 = max(0, int(np.ceil(left - 0.5))), min(w, int(np.ceil(centre + half - 0.5)))
            top = horizon - f * (sp.z1 - eye) / z
            bottom = horizon - f * (sp.z0 - eye) / z
            r0, r1 = max(0, int(np.ceil(top - 0.5))), min(h, int(np.ceil(bottom - 0.5)))
            if c0 >= c1 or r0 >= r1:
                continue
            tc = ((self.centres_x[c0:c1] - left) * (tex.width / (2 * half))).astype(np.int32)
            tr = ((self.centres_y[r0:r1] - top) * (tex.height / (bottom - top))).astype(np.int32)
            np.minimum(tc, tex.width - 1, out=tc)
            np.minimum(tr, tex.height - 1, out=tr)
            assert tex.alpha is not None
            mask = tex.alpha[tr[:, None], tc[None, :]]
            mask &= (depth[c0:c1] > z)[None, :]
            level = store.level_of(sp.brightness / (1 + scene.attenuation * z))
            texels = (tr * tex.width + (tex.offset + level * tex.size))[:, None] + tc[None, :]
            np.copyto(index[r0:r1, c0:c1], texels, where=mask)

    def render(self, x: float, y: float, heading: float, sprites: list[Sprite]) -> np.ndarray:
        """A new (H, W, 3) uint8 frame."""
        assert self.scene is not None
        index, _ = self.index_image(x, y, heading, sprites)
        return packed_to_rgb(self.scene.store.data.take(index, mode="clip"))


def packed_to_rgb(packed: np.ndarray) -> np.ndarray:
    """(H, W) uint32 texels → a new (H, W, 3) uint8 array.

    Each texel is written as 4 bytes at a 3-byte stride, in order, so every store's 4th byte (zero) is
    overwritten by the next texel's red; one spare byte at the end takes the last one. ~10x faster than
    slicing channels off a (H, W, 4) view.
    """
    h, w = packed.shape
    n = h * w
    buf = np.empty(n * 3 + 1, dtype=np.uint8)
    np.ndarray(shape=(n,), dtype=np.uint32, buffer=buf, strides=(3,))[...] = packed.reshape(n)
    return buf[: n * 3].reshape(h, w, 3)
