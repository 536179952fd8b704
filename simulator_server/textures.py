"""Procedural textures and sprites, and the store that holds them pre-shaded as packed uint32 texels.

Every pixel of a frame is one index into the store, so a frame is one `np.take`. Each texture is kept at
`levels` light levels (level k is the texture times (k+1)/levels), so lighting costs an index offset
instead of a multiply per pixel.

Textures are a function of a small key (palette entry, style, variant), never of the round's generator,
so each is generated and shaded once per process, into one store shared by every round and environment
(`shared_store()`): a reset builds no texture. The first version rebuilt and re-shaded every texture, the
floor at the room's full size, in every reset (15-45 ms); this is what brought resets to about a
millisecond.
"""

from __future__ import annotations

import zlib
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np

# Palettes avoid the task colours: red (flag), gold (objects), black (disks), white-yellow (line).
WALL_COLOURS = np.array(
    [[96, 120, 160], [110, 150, 110], [170, 160, 130], [140, 140, 150], [130, 110, 150], [90, 140, 140],
     [160, 130, 110], [120, 130, 90]],
    dtype=np.float32,
)  # fmt: skip
FLOOR_COLOURS = np.array(
    [[120, 100, 80], [95, 95, 100], [80, 105, 85], [110, 110, 120], [135, 115, 95], [85, 95, 115]],
    dtype=np.float32,
)  # fmt: skip
CEILING_COLOURS = np.array([[200, 200, 195], [185, 190, 200], [205, 195, 180]], dtype=np.float32)
GOLD = np.array([222, 180, 60], dtype=np.float32)
FLAG_RED = np.array([205, 25, 25], dtype=np.float32)
TILE = 64  # floors, paints and ceilings are periodic tiles of TILE x TILE texels (a power of two)
VARIANTS = 2  # noise variants of each palette entry and style


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(…, 3) uint8 → (…,) uint32 as little-endian R, G, B, 0 bytes."""
    rgb = rgb.astype(np.uint32)
    return rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16)


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """Inverse of `pack_rgb`."""
    return packed[..., None].view(np.uint8).reshape(*packed.shape, 4)[..., :3]


@dataclass(frozen=True)
class Texture:
    """Where a texture lives in the store: level k starts at `offset + k * size`."""

    offset: int
    width: int
    height: int
    alpha: np.ndarray | None = None  # (h, w) bool for sprites

    @property
    def size(self) -> int:
        """Texels per level."""
        return self.width * self.height


@dataclass(frozen=True)
class Shaded:
    """One texture, generated and shaded once: its RGB (for the top-down view) and `levels` packed copies."""

    rgb: np.ndarray  # (h, w, 3) uint8, read-only
    alpha: np.ndarray | None  # (h, w) bool, read-only
    levels: np.ndarray  # (levels * h * w,) uint32, read-only


def key_rng(key: Hashable) -> np.random.Generator:
    """A generator seeded by `key` alone (stable across processes, unlike `hash`)."""
    return np.random.default_rng(zlib.crc32(repr(key).encode()))


def shade(levels: int, image: np.ndarray) -> Shaded:
    """An (h, w, 3|4) uint8 image at `levels` light levels (level k is the image times (k+1)/levels)."""
    rgb = np.ascontiguousarray(image[..., :3])
    alpha = image[..., 3] > 127 if image.shape[2] == 4 else None
    factors = (np.arange(levels, dtype=np.float32) + 1) / levels
    lit = np.clip(rgb.astype(np.float32)[None] * factors[:, None, None, None] + 0.5, 0, 255).astype(np.uint8)
    packed = pack_rgb(lit).reshape(-1)
    for array in (rgb, packed) if alpha is None else (rgb, alpha, packed):
        array.flags.writeable = False
    return Shaded(rgb, alpha, packed)


class TextureStore:
    """Every texture of this process at one number of light levels, pre-shaded, in one flat uint32 array.

    Shared by all rounds and environments (`shared_store(levels)`): a texture is generated and shaded the
    first time a round asks for its key and keeps its offset for good, so a reset builds nothing and frames
    of several environments can be gathered from one array at once. Keys are few and bounded (palette
    entries × styles × variants, the sprites, the tasks' paints: about 90 textures, under 20 MB at 12
    levels). `data` grows (by doubling) when a new texture is added; read it afresh for each frame.
    """

    def __init__(self, levels: int) -> None:
        self.levels = levels
        self.entries: dict[Hashable, tuple[Texture, Shaded]] = {}
        self._used = 0
        self.data = np.zeros(1 << 16, dtype=np.uint32)

    def add(self, key: tuple[Any, ...]) -> Texture:
        """The texture `key` (made the first time by `texture_for(key)`); adding a key again returns the same
        texture."""
        known = self.entries.get(key)
        if known is not None:
            return known[0]
        entry = shade(self.levels, texture_for(key))
        h, w = entry.rgb.shape[:2]
        texture = Texture(self._used, w, h, entry.alpha)
        end = self._used + entry.levels.size
        if end > self.data.size:
            grown = np.zeros(max(end, 2 * self.data.size), dtype=np.uint32)
            grown[: self._used] = self.data[: self._used]
            self.data = grown  # a new array: frames being drawn from the old one stay valid
        self.data[self._used : end] = entry.levels
        self._used = end
        self.entries[key] = (texture, entry)
        return texture

    def rgb(self, key: Hashable) -> np.ndarray:
        """The unshaded RGB of texture `key`."""
        return self.entries[key][1].rgb

    def level(self, brightness: np.ndarray | float) -> np.ndarray:
        """Light level index for a brightness in [0, 1] (clipped)."""
        return np.clip(np.rint(np.asarray(brightness) * self.levels) - 1, 0, self.levels - 1).astype(np.int32)

    def level_of(self, brightness: float) -> int:
        """`level()` of one brightness, without numpy's per-call cost (`round` rounds half to even, as `rint`)."""
        return min(max(round(brightness * self.levels) - 1, 0), self.levels - 1)


def texture_for(key: tuple[Any, ...]) -> np.ndarray:
    """The image of texture `key`: ("floor", colour, style, variant), ("wall", colour, style, variant),
    ("ceiling", colour, variant) with colours as palette indices, ("paint", (r, g, b)), or ("sprite", name)."""
    kind = key[0]
    if kind == "floor":
        return floor_texture(key_rng(key), FLOOR_COLOURS[key[1]], key[2], (TILE, TILE), tile=8)
    if kind == "wall":
        return wall_texture(key_rng(key), WALL_COLOURS[key[1]], key[2])
    if kind == "ceiling":
        return ceiling_texture(key_rng(key), CEILING_COLOURS[key[1]])
    if kind == "paint":
        return paint_texture(key_rng(key), np.array(key[1], dtype=np.float32))
    if kind == "sprite":
        return flag_sprite() if key[1] == "flag" else on_pedestal(key[1])
    raise ValueError(f"unknown texture key {key!r}")


_STORES: dict[int, TextureStore] = {}


def shared_store(levels: int) -> TextureStore:
    """This process's store of textures at `levels` light levels."""
    store = _STORES.get(levels)
    if store is None:
        store = _STORES[levels] = TextureStore(levels)
    return store


# --- textures -----------------------------------------------------------------------------------------


def _noise(rng: np.random.Generator, shape: tuple[int, ...], amount: float) -> np.ndarray:
    return 1.0 + rng.uniform(-amount, amount, size=shape).astype(np.float32)


WALL_STYLES, FLOOR_STYLES = 3, 2


def wall_texture(rng: np.random.Generator, colour: np.ndarray, style: int, size: int = 64) -> np.ndarray:
    """A square wall texture covering the wall's height: bricks (style 0), panels (1) or plaster (2)."""
    y, x = np.mgrid[0:size, 0:size]
    shade = np.ones((size, size), dtype=np.float32)
    if style == 0:  # bricks: 8 courses, staggered
        course = y // (size // 8)
        bx = (x + (course % 2) * (size // 8)) // (size // 4)
        brick = _noise(rng, (8, 5), 0.12)[course, bx]
        mortar = ((y % (size // 8)) == 0) | (((x + (course % 2) * (size // 8)) % (size // 4)) == 0)
        shade = np.where(mortar, 1.25, brick)
    elif style == 1:  # vertical panels with a dark seam
        shade = np.where(x % (size // 4) == 0, 0.7, _noise(rng, (4,), 0.08)[x // (size // 4)])
        shade = shade * np.where((y == size // 3) | (y == size // 3 + 1), 0.8, 1.0)
    shade = shade * _noise(rng, (size, size), 0.06)
    return np.clip(colour[None, None] * shade[..., None], 0, 255).astype(np.uint8)


def floor_texture(
    rng: np.random.Generator, colour: np.ndarray, style: int, shape: tuple[int, int], tile: int
) -> np.ndarray:
    """A periodic floor tile of `shape` texels: squares (style 0) or planks (1) of `tile` texels, with grain.
    `shape` must be a multiple of 4 * tile so the pattern repeats seamlessly."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    if style == 0:
        checker = ((x // tile + y // tile) % 2).astype(np.float32)
        shade = 0.9 + 0.14 * checker
    else:
        plank = (x // tile).astype(np.int64)  # planks 1 tile wide, 4 long; narrower ones alias into streaks
        offsets = rng.integers(0, 4 * tile, size=plank.max() + 1)
        seam = ((y + offsets[plank]) % (4 * tile) == 0) | (x % tile == 0)
        shade = np.where(seam, 0.75, _noise(rng, (int(plank.max()) + 1,), 0.08)[plank])
    shade = shade * _noise(rng, (h, w), 0.05)
    return np.clip(colour[None, None] * shade[..., None], 0, 255).astype(np.uint8)


def paint_texture(rng: np.random.Generator, colour: np.ndarray, size: int = TILE) -> np.ndarray:
    """A periodic tile of paint (a task's floor marks): `colour` with a faint grain."""
    return np.clip(colour[None, None] * _noise(rng, (size, size), 0.04)[..., None], 0, 255).astype(np.uint8)


def ceiling_texture(rng: np.random.Generator, colour: np.ndarray, size: int = 64) -> np.ndarray:
    """A repeating ceiling tile with a faint grid."""
    y, x = np.mgrid[0:size, 0:size]
    shade = np.where((x == 0) | (y == 0), 0.85, 1.0) * _noise(rng, (size, size), 0.03)
    return np.clip(colour[None, None] * shade[..., None], 0, 255).astype(np.uint8)


# --- sprites (RGBA; drawn as billboards) -----------------------------------------------------------------


def _rgba(mask: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    out = np.zeros((*mask.shape, 4), dtype=np.uint8)
    out[..., :3] = np.clip(rgb, 0, 255).astype(np.uint8)
    out[..., 3] = np.where(mask, 255, 0)
    return out


def _gold(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    x = (np.arange(w, dtype=np.float32) + 0.5) / w
    shine = 0.55 + 0.45 * np.cos((x - 0.4) * np.pi)[None, :] + 0.25 * np.exp(-(((x - 0.35) / 0.06) ** 2))[None, :]
    return GOLD[None, None] * np.repeat(shine, h, axis=0)[..., None]


FLAG_SIZE = (0.5, 0.8)  # metres wide and tall; the cloth hangs from 0.78 m down to about 0.38 m


def flag_sprite() -> np.ndarray:
    """A red flag on a grey pole: 32 × 51 texels for 0.5 m × 0.8 m, the cloth in the top 26 texels.

    Low, for the 0.4 m eye: the cloth (0.38-0.78 m, about the eye's height to 0.38 m above it) is wholly in
    the frame from 1.2 m, and more than half of it until the agent reaches the flag (0.55 m). With the first
    world's 1.6 m flag the cloth was above the frame from 1.8 m in (a learner saw a bare pole for the last
    metres: 70.7 % success); a 1.0 m flag still lost it in the last 0.3 m (87.0 %, with a learner that
    stopped at 0.56-0.64 m and turned for ever)."""
    h, w = 51, 32
    y, x = np.mgrid[0:h, 0:w]
    pole = (x >= 3) & (x <= 5)
    cloth = (x > 5) & (y >= 2) & (y < 28 - (x - 5) // 4)
    rgb = np.zeros((h, w, 3), dtype=np.float32)
    rgb[pole] = (90, 90, 95)
    wave = 0.8 + 0.2 * np.sin(x / 3.0)
    rgb[cloth] = (FLAG_RED[None, None] * wave[..., None])[cloth]
    return _rgba(pole | cloth, rgb)


def _pedestal_sprite() -> np.ndarray:
    """A stone pedestal, shaded like a cylinder: 24 × 32 texels for 0.6 m × 0.8 m."""
    h, w = 32, 24
    y, x = np.mgrid[0:h, 0:w]
    round_shade = 0.55 + 0.45 * np.cos(((x + 0.5) / w - 0.45) * np.pi)
    rim = np.where(y < 3, 1.2, 1.0)
    rgb = np.array([150, 148, 140], dtype=np.float32)[None, None] * (round_shade * rim)[..., None]
    return _rgba(np.ones((h, w), dtype=bool), rgb)


def object_sprite(kind: str) -> np.ndarray:
    """A gold object, 32 × 32 texels for 0.5 m × 0.5 m: trophy, ball, bottle, lamp or weight."""
    n = 32
    y, x = np.mgrid[0:n, 0:n].astype(np.float32) + 0.5
    cx = n / 2
    if kind == "trophy":
        bowl = (y >= 2) & (y < 16) & (np.abs(x - cx) < 10 - (y - 2) * 0.35)
        handles = ((np.hypot(x - (cx - 10), y - 8) < 5) | (np.hypot(x - (cx + 10), y - 8) < 5)) & ~(
            (np.hypot(x - (cx - 10), y - 8) < 3) | (np.hypot(x - (cx + 10), y - 8) < 3)
        )
        stem = (y >= 16) & (y < 25) & (np.abs(x - cx) < 2)
        base = (y >= 25) & (y < 31) & (np.abs(x - cx) < 8)
        mask = bowl | handles | stem | base
    elif kind == "ball":
        mask = np.hypot(x - cx, y - 17) < 13
    elif kind == "bottle":
        body = (y >= 13) & (y < 31) & (np.abs(x - cx) < 7)
        shoulder = (y >= 9) & (y < 13) & (np.abs(x - cx) < 3 + (y - 9))
        neck = (y >= 2) & (y < 9) & (np.abs(x - cx) < 3)
        mask = body | shoulder | neck
    elif kind == "lamp":
        shade = (y >= 2) & (y < 13) & (np.abs(x - cx) < 4 + (y - 2) * 0.9)
        stem = (y >= 13) & (y < 27) & (np.abs(x - cx) < 1.5)
        base = (y >= 27) & (y < 31) & (np.abs(x - cx) < 8)
        mask = shade | stem | base
    elif kind == "weight":
        ball = np.hypot(x - cx, y - 21) < 10
        ring = (np.hypot(x - cx, y - 8) < 7) & (np.hypot(x - cx, y - 8) > 4)
        mask = ball | ring
    else:
        raise ValueError(f"unknown object {kind!r}")
    return _rgba(mask, _gold(mask))


WRONG_OBJECTS = ("ball", "bottle", "lamp", "weight")


PEDESTAL_SIZE = (0.6, 0.9)  # metres wide and tall, the object included: pedestal 0.4 m, object 0.5 m


def on_pedestal(kind: str) -> np.ndarray:
    """A gold object standing on a pedestal, as one sprite (one sprite draws faster than two):
    24 × 36 texels for 0.6 m × 0.9 m (pedestal 0.4 m, object 0.5 m; 0.025 m a texel).

    Low, for the 0.4 m eye: the object spans 0-0.5 m above the eye, wholly in the frame from 1.5 m and in
    part until it is reached, so trophy and wrong object stay apart to the end (on the first world's 0.8 m
    pedestal only the bare pedestals were in view for the last metre)."""
    import cv2

    pedestal = cv2.resize(_pedestal_sprite(), (24, 16), interpolation=cv2.INTER_AREA)
    thing = cv2.resize(object_sprite(kind), (20, 20), interpolation=cv2.INTER_NEAREST)
    out = np.zeros((36, 24, 4), dtype=np.uint8)
    out[20:] = pedestal
    out[:20, 2:22] = thing
    return out
