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
    """What the renderer needs of a round; built by the world at reset."""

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


class Renderer:
    """Renders (H, W, 3) uint8 frames of a `Scene` from a pose."""

    def __init__(self, camera: CameraConfig, wall_height: float) -> None:
        self.camera = camera
        self.width, self.height = camera.width, camera.height
        self.focal = np.float32(camera.focal)
        self.eye = np.float32(wall_height / 2)
        self.wall_height = np.float32(wall_height)
        half_tan = (camera.width / 2) / camera.focal
        self.column_offsets = (((2 * np.arange(self.width) + 1) / self.width - 1) * half_tan).astype(np.float32)
        rows = np.arange(self.height, dtype=np.float32) + 0.5 - self.height / 2
        self.rows = rows
        self.abs_rows = np.abs(rows)[:, None]
        self.horizon = self.height // 2
        lower = rows[self.horizon :]
        # The floor distance depends on the row only; the ceiling row mirrored about the horizon sees the
        # same distance (the eye is halfway up), so both halves share these.
        self.floor_distance = (self.eye * self.focal / lower).astype(np.float32)[:, None]
        self.columns = np.arange(self.width)
        self.centres_x = self.columns.astype(np.float32) + np.float32(0.5)
        self.centres_y = np.arange(self.height, dtype=np.float32) + np.float32(0.5)
        self.eye_focal = np.float32(self.eye * self.focal)
        self.scene: Scene | None = None

    def set_scene(self, scene: Scene) -> None:
        """Use `scene` for the following frames; precomputes the per-row light levels."""
        self.scene = scene
        store = scene.store
        fd = self.floor_distance[:, 0]
        floor_level = store.level(scene.floor_brightness / (1 + scene.attenuation * fd))
        self.floor_row_base = (scene.floor.offset + floor_level * scene.floor.size)[:, None]
        # The ceiling row mirrored onto the floor row at the same distance (floor order: near to far).
        ceiling_level = store.level(scene.ceiling_brightness / (1 + scene.attenuation * fd))
        self.ceiling_row_base = (scene.ceiling.offset + ceiling_level * scene.ceiling.size)[:, None]
        self.floor_scale = np.float32(1.0 / scene.floor_texel)
        self.floor_distance_texels = self.floor_distance * self.floor_scale
        size = scene.wall_texture_size
        self.rows_by_size = self.rows[:, None] * np.float32(size / (float(self.focal) * float(self.wall_height)))
        walls = scene.walls.astype(np.float32)
        self.wall_a = walls[:, :2]
        self.wall_e = walls[:, 2:] - walls[:, :2]
        self.wall_length = np.linalg.norm(self.wall_e, axis=1).astype(np.float32)
        self.wall_texels_per_m = np.float32(scene.wall_texture_size / float(self.wall_height))

    def cast(self, x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Ray directions (W, 2) and, per column, the depth, wall index and distance along that wall."""
        c, s = np.cos(heading), np.sin(heading)
        # direction of column i: forward + offset_i * right, right = (sin, -cos)
        dirs = np.empty((self.width, 2), dtype=np.float32)
        np.multiply(self.column_offsets, np.float32(s), out=dirs[:, 0])
        dirs[:, 0] += np.float32(c)
        np.multiply(self.column_offsets, np.float32(-c), out=dirs[:, 1])
        dirs[:, 1] += np.float32(s)
        ap = self.wall_a - np.array([x, y], dtype=np.float32)
        e = self.wall_e
        nw = len(e)
        # cross(d, e) and cross(a - p, d) for all rays and walls at once, as one (W, 2) @ (2, 2S) product.
        m = np.empty((2, 2 * nw), dtype=np.float32)
        m[0, :nw], m[1, :nw] = e[:, 1], -e[:, 0]
        m[0, nw:], m[1, nw:] = -ap[:, 1], ap[:, 0]
        prod = dirs @ m
        denom = prod[:, :nw]
        inv = np.float32(1.0) / np.where(denom == 0, np.float32(1e-30), denom)
        t = (ap[:, 0] * e[:, 1] - ap[:, 1] * e[:, 0])[None, :] * inv
        u = prod[:, nw:] * inv
        t[(t <= 1e-4) | (u < 0) | (u > 1)] = np.inf
        seg = t.argmin(axis=1)
        depth = t[self.columns, seg]
        along = u[self.columns, seg] * self.wall_length[seg]
        return dirs, depth, seg, along

    def index_image(self, x: float, y: float, heading: float, sprites: list[Sprite]) -> tuple[np.ndarray, np.ndarray]:
        """The (H, W) store indices of a frame, and the per-column wall depth."""
        scene = self.scene
        assert scene is not None, "set_scene first"
        dirs, depth, seg, along = self.cast(x, y, heading)
        np.minimum(depth, np.float32(1e4), out=depth)
        h2 = self.horizon

        # walls: light level and texel column per column, texel row per pixel
        size = scene.wall_texture_size
        level = scene.store.level(scene.wall_brightness[seg] / (1 + np.float32(scene.attenuation) * depth))
        col_base = (
            scene.wall_offsets[seg]
            + level * (size * size)
            + ((along * self.wall_texels_per_m).astype(np.int32) & (size - 1))
        )
        # Rows inside a wall's span map into [0, size) by construction; the mask keeps the rest from showing.
        index = (self.rows_by_size * depth[None, :] + np.float32(size / 2)).astype(np.int32)
        index *= size
        index += col_base[None, :]
        is_wall = self.abs_rows < (self.eye_focal / depth)[None, :]

        # floor (lower half): the world point of each pixel, as a texel of the room's floor texture
        fo_x, fo_y = scene.floor_origin
        fx = (self.floor_distance_texels * dirs[:, 0][None, :] + np.float32((x - fo_x) * self.floor_scale)).astype(
            np.int32
        )
        fy = (self.floor_distance_texels * dirs[:, 1][None, :] + np.float32((y - fo_y) * self.floor_scale)).astype(
            np.int32
        )
        floor_index = fy * np.int32(scene.floor.width)
        floor_index += fx
        floor_index += self.floor_row_base
        # ceiling (upper half): the mirror row sees the same (x, y), on a tile of twice the texel, repeated
        cw = scene.ceiling.width
        ceiling_index = ((fy >> 1) & (cw - 1)) * cw
        ceiling_index += (fx >> 1) & (cw - 1)
        ceiling_index += self.ceiling_row_base

        np.copyto(index[h2:], floor_index, where=~is_wall[h2:])
        np.copyto(index[:h2], ceiling_index[::-1], where=~is_wall[:h2])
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
        store = scene.store
        for z, centre, half, sp in placed:
            tex = sp.texture
            left = centre - half
            c0, c1 = max(0, int(np.ceil(left - 0.5))), min(w, int(np.ceil(centre + half - 0.5)))
            top = h / 2 - f * (sp.z1 - eye) / z
            bottom = h / 2 - f * (sp.z0 - eye) / z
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
            level = int(store.level(sp.brightness / (1 + scene.attenuation * z)))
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
