"""The renderer's per-pixel work as compiled loops (numba): one pass over the columns, one over the pixels.

`index_image` casts the W rays against the walls and writes every pixel's store index (walls, floor with its
paint, ceiling); `draw_sprite` overwrites a sprite's opaque texels nearer than the wall; `gather_rgb` turns
store indices into RGB bytes. They compute exactly the float32 operations
of the numpy formulation they replaced, in the same order, so frames are bit-identical to it
(`tests/test_sim_kernels.py` compares them with `simulator_server.raycast_reference` on thousands of poses):

- every product and sum is a float32 operation (no float64 intermediate, no fast-math reassociation, no
  contraction into fused multiply-adds except where written);
- the two cross products of the cast are written as one fused multiply-add, `fma(d_y, m_y, d_x * m_x)`:
  what the BLAS kernel of a (W, 2) @ (2, 2S) float32 product computes (measured on this project's machines'
  OpenBLAS at every shape), so the last bit of a depth, which decides a pixel at a wall's edge now and then,
  is the same. Where a BLAS multiplies without fused multiply-adds the numpy formulation would differ, not the
  kernels: they are the same on every machine;
- float → int32 conversions truncate towards zero, as numpy's `astype`; store and paint lookups clip their
  index, as `take(mode="clip")`.

Compiled on first use and cached beside this file (`cache=True`), so later processes load them in
milliseconds. Set `NUMBA_DISABLE_JIT=1` to run them as plain Python (slow; for debugging).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_TINY = np.float32(1e-30)  # the cast's stand-in for a zero denominator
_NEAR = np.float32(1e-4)  # hits nearer than this along a ray are misses
_FAR = np.float32(1e4)  # depths are clipped here
_INF = np.float32(np.inf)


@intrinsic
def _fma32(typingctx, a, b, c):
    """a * b + c with one rounding (float32)."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


@njit(cache=True, nogil=True)
def index_image(
    index: np.ndarray,  # (H, W) int32, written
    depth: np.ndarray,  # (W,) float32, written: per-column wall depth, clipped to 1e4
    pose: np.ndarray,  # (8,) float32: cos, sin, -cos, x, y, camera x, camera y (floor texels), 0
    column_offsets: np.ndarray,  # (W,) float32
    wall_a: np.ndarray,  # (S, 2) float32
    wall_e: np.ndarray,  # (S, 2) float32
    wall_length: np.ndarray,  # (S,) float32
    wall_offsets: np.ndarray,  # (S,) int32
    wall_brightness: np.ndarray,  # (S,) float32
    rows_by_size: np.ndarray,  # (H,) float32
    row_texels: np.ndarray,  # (H,) float32
    row_base: np.ndarray,  # (H,) int32
    paint: np.ndarray,  # (R * C,) uint8, the paint map's rows one after another; empty without paint
    paint_cols: int,  # C
    paint_offsets: np.ndarray,  # (256,) int32
    params: np.ndarray,  # (5,) float32: attenuation, light levels, wall texels per m, wall row offset, size
    split: int,
    tile_mask: int,
    tile_shift: int,
) -> None:
    """Write the store index of every pixel (sprites apart) and the depth of every column's wall."""
    h, w = index.shape
    nw = wall_a.shape[0]
    c, s, neg_c, x, y, cam_x, cam_y = pose[0], pose[1], pose[2], pose[3], pose[4], pose[5], pose[6]
    half_x, half_y = cam_x * np.float32(0.5), cam_y * np.float32(0.5)
    attenuation, levels, texels_per_m, row_offset, size_f = params[0], params[1], params[2], params[3], params[4]
    size = np.int32(size_f)
    top_level = levels - _F1
    dir_x = np.empty(w, dtype=np.float32)
    dir_y = np.empty(w, dtype=np.float32)
    col_base = np.empty(w, dtype=np.int32)
    for i in range(w):
        off = column_offsets[i]
        dx = off * s + c
        dy = off * neg_c + s
        dir_x[i], dir_y[i] = dx, dy
        best, seg, along = _INF, 0, _F0
        for k in range(nw):
            ex, ey = wall_e[k, 0], wall_e[k, 1]
            apx, apy = wall_a[k, 0] - x, wall_a[k, 1] - y
            denom = _fma32(dy, -ex, dx * ey)
            inv = _F1 / (_TINY if denom == _F0 else denom)
            t = (apx * ey + -apy * ex) * inv
            u = _fma32(dy, apx, dx * -apy) * inv
            if t != t:  # NaN: numpy's argmin takes the first NaN
                best, seg, along = t, k, u
                break
            if t <= _NEAR or u < _F0 or u > _F1:
                continue
            if t < best:
                best, seg, along = t, k, u
        d = _FAR if best >= _FAR else best  # np.minimum: a NaN stays NaN
        depth[i] = d
        bright = wall_brightness[seg] / (_F1 + attenuation * d)
        level = min(max(np.rint(bright * levels) - _F1, _F0), top_level)
        column = np.int32(along * wall_length[seg] * texels_per_m) & (size - 1)
        col_base[i] = np.int32(level) * size * size + wall_offsets[seg] + column
    cells = paint.shape[0]
    for r in range(h):
        rbs, rt, base = rows_by_size[r], row_texels[r], row_base[r]
        floor = r >= split
        ox, oy = (cam_x, cam_y) if floor else (half_x, half_y)
        for i in range(w):
            t = rbs * depth[i] + row_offset
            if t >= _F0 and t < size_f:
                index[r, i] = np.int32(t) * size + col_base[i]
                continue
            tx = np.int32(rt * dir_x[i] + ox)
            ty = np.int32(rt * dir_y[i] + oy)
            v = ((ty & tile_mask) << tile_shift) + (tx & tile_mask) + base
            if floor and cells:
                cell = min(max(ty * paint_cols + tx, 0), cells - 1)
                v += paint_offsets[paint[cell]]
            index[r, i] = v


@njit(cache=True, nogil=True)
def gather_rgb(data: np.ndarray, index: np.ndarray, out: np.ndarray) -> None:
    """out[r, c] = the RGB bytes of packed texel data[index[r, c]] (index clipped to the store)."""
    h, w = index.shape
    last = data.shape[0] - 1
    for r in range(h):
        for i in range(w):
            v = data[min(max(index[r, i], 0), last)]
            out[r, i, 0] = v & 0xFF
            out[r, i, 1] = (v >> 8) & 0xFF
            out[r, i, 2] = (v >> 16) & 0xFF


@njit(cache=True, nogil=True)
def draw_sprite(
    index: np.ndarray,  # (H, W) int32, updated
    depth: np.ndarray,  # (W,) float32: the walls' depths
    alpha: np.ndarray,  # (th, tw) bool: the sprite texture's opaque texels
    box: np.ndarray,  # (4,) int64: first column, end column, first row, end row on screen (clipped)
    place: np.ndarray,  # (5,) float64: left edge, texels per column, top edge, texels per row, depth
    base: int,  # store offset of the texture's light level
) -> None:
    """Overwrite with the sprite's texels the pixels of `box` where it is opaque and nearer than the wall.

    Texel coordinates are float64, as numpy computes them from the float64 placement (pixel centres minus
    the edge, times the scale, truncated, then clipped to the texture).
    """
    th, tw = alpha.shape
    left, kx, top, ky, z = place[0], place[1], place[2], place[3], place[4]
    for r in range(box[2], box[3]):
        tr = min(np.int32((r + 0.5 - top) * ky), th - 1)
        for i in range(box[0], box[1]):
            if not depth[i] > z:  # a float32 depth compared as float64, as numpy promotes it
                continue
            tc = min(np.int32((i + 0.5 - left) * kx), tw - 1)
            if alpha[tr, tc]:
                index[r, i] = base + tr * tw + tc
