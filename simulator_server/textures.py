"""Procedural textures and sprites, and the store that holds them pre-shaded as packed uint32 texels.

Every pixel of a frame is one index into the store, so a frame is one `np.take`. Each texture is kept at
`levels` light levels (level k is the texture times (k+1)/levels), so lighting costs an index offset
instead of a multiply per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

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
LINE_COLOUR = np.array([235, 225, 120], dtype=np.float32)
ARROW_COLOUR = np.array([40, 90, 200], dtype=np.float32)
DISK_COLOUR = np.array([12, 12, 12], dtype=np.float32)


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


class TextureStore:
    """All textures of one round, pre-shaded, in one flat uint32 array."""

    def __init__(self, levels: int) -> None:
        self.levels = levels
        self.factors = (np.arange(levels, dtype=np.float32) + 1) / levels
        self._pending: list[tuple[Texture, np.ndarray]] = []
        self._next = 0
        self.data = np.zeros(0, dtype=np.uint32)

    def add(self, image: np.ndarray) -> Texture:
        """Queue an (h, w, 3) RGB or (h, w, 4) RGBA uint8 image; call `build()` when all are added."""
        h, w = image.shape[:2]
        alpha = image[..., 3] > 127 if image.shape[2] == 4 else None
        texture = Texture(self._next, w, h, alpha)
        self._pending.append((texture, np.ascontiguousarray(image[..., :3])))
        self._next += self.levels * w * h
        return texture

    def build(self) -> None:
        """Allocate the store and shade every queued texture into it."""
        self.data = np.zeros(self._next, dtype=np.uint32)
        for texture, rgb in self._pending:
            self.update(texture, rgb)
        self._pending.clear()

    def update(self, texture: Texture, rgb: np.ndarray, rows: slice = slice(None), cols: slice = slice(None)) -> None:
        """Re-shade a texture, or the window `rows` × `cols` of it, from new RGB texels."""
        full = self.data[texture.offset : texture.offset + self.levels * texture.size]
        levels = full.reshape(self.levels, texture.height, texture.width)
        patch = rgb[rows, cols].astype(np.float32)
        for k, factor in enumerate(self.factors):
            levels[k, rows, cols] = pack_rgb(np.clip(patch * factor + 0.5, 0, 255).astype(np.uint8))

    def level(self, brightness: np.ndarray | float) -> np.ndarray:
        """Light level index for a brightness in [0, 1] (clipped)."""
        return np.clip(np.rint(np.asarray(brightness) * self.levels) - 1, 0, self.levels - 1).astype(np.int32)


# --- textures -----------------------------------------------------------------------------------------


def _noise(rng: np.random.Generator, shape: tuple[int, ...], amount: float) -> np.ndarray:
    return 1.0 + rng.uniform(-amount, amount, size=shape).astype(np.float32)


def wall_texture(rng: np.random.Generator, colour: np.ndarray, size: int = 64) -> np.ndarray:
    """A square wall texture covering the wall's height: bricks, panels or plaster."""
    style = rng.integers(3)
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


def floor_texture(rng: np.random.Generator, colour: np.ndarray, shape: tuple[int, int], tile: int) -> np.ndarray:
    """The base floor (before tasks paint on it): tiles or planks of `tile` texels, with grain."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w]
    if rng.integers(2) == 0:
        checker = ((x // tile + y // tile) % 2).astype(np.float32)
        shade = 0.9 + 0.14 * checker
    else:
        plank = (x // (tile // 2 or 1)).astype(np.int64)
        offsets = rng.integers(0, 4 * tile, size=plank.max() + 1)
        seam = ((y + offsets[plank]) % (4 * tile) == 0) | (x % (tile // 2 or 1) == 0)
        shade = np.where(seam, 0.75, _noise(rng, (int(plank.max()) + 1,), 0.08)[plank])
    shade = shade * _noise(rng, (h, w), 0.05)
    return np.clip(colour[None, None] * shade[..., None], 0, 255).astype(np.uint8)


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


def flag_sprite() -> np.ndarray:
    """A red flag on a grey pole: 32 × 64 texels for 0.5 m × 1.6 m."""
    h, w = 64, 32
    y, x = np.mgrid[0:h, 0:w]
    pole = (x >= 3) & (x <= 5)
    cloth = (x > 5) & (y >= 2) & (y < 24 - (x - 5) // 4)
    rgb = np.zeros((h, w, 3), dtype=np.float32)
    rgb[pole] = (90, 90, 95)
    wave = 0.8 + 0.2 * np.sin(x / 3.0)
    rgb[cloth] = (FLAG_RED[None, None] * wave[..., None])[cloth]
    return _rgba(pole | cloth, rgb)


def pedestal_sprite() -> np.ndarray:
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


def on_pedestal(kind: str) -> np.ndarray:
    """A gold object standing on a pedestal, as one sprite (one sprite draws faster than two):
    24 × 52 texels for 0.6 m × 1.3 m (pedestal 0.8 m, object 0.5 m)."""
    import cv2

    pedestal = pedestal_sprite()  # 24 x 32, 0.025 m a texel
    thing = cv2.resize(object_sprite(kind), (20, 20), interpolation=cv2.INTER_NEAREST)
    out = np.zeros((52, 24, 4), dtype=np.uint8)
    out[20:] = pedestal
    out[:20, 2:22] = thing
    return out
