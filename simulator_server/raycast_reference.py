"""The renderer's index image as whole-array numpy operations: the specification the compiled kernels match.

This is the formulation the world's golden frames were made with (a few dozen numpy calls a frame, ~90 µs at
120×90). `Renderer` no longer runs it; tests compare `kernels.index_image` with it pixel for pixel on many
poses of every task, so a change to either that alters a single bit shows. It reads the renderer's
per-scene tables (`Renderer.set_scene`) and builds the few it needs of its own.
"""

from __future__ import annotations

import numpy as np

from simulator_server.raycast import Renderer, Sprite


def cast(r: Renderer, x: float, y: float, heading: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ray directions (W, 2) and, per column, the depth, wall index and distance along that wall."""
    c, s = np.cos(heading), np.sin(heading)
    # direction of column i: forward + offset_i * right, right = (sin, -cos)
    dirs = r.column_offsets[:, None] * np.array([s, -c], dtype=np.float32)
    dirs += np.array([c, s], dtype=np.float32)
    a, e = r.wall_a, r.wall_e
    nw = len(e)
    # a (2, 2S) matrix: [e_y; -e_x] for cross(d, e), then [-(a - p)_y; (a - p)_x] for cross(a - p, d),
    # written as [-a_y; a_x] - [-p_y; p_x] (negation and subtraction commute exactly)
    m = np.empty((2, 2 * nw), dtype=np.float32)
    m[0, :nw], m[1, :nw] = e[:, 1], -e[:, 0]
    pose = np.array([[-y], [x]], dtype=np.float32)
    np.subtract(np.stack([-a[:, 1], a[:, 0]]), pose, out=m[:, nw:])
    # cross(d, e) and cross(a - p, d) for all rays and walls at once, as one (W, 2) @ (2, 2S) product
    prod = dirs @ m
    denom = prod[:, :nw]
    inv = np.float32(1.0) / np.where(denom == 0, np.float32(1e-30), denom)
    # cross(a - p, e) per wall: (a - p)_x e_y + (-(a - p)_y) e_x
    terms = m[:, nw:] * np.ascontiguousarray(e.T)
    t = (terms[1] + terms[0])[None, :] * inv
    u = prod[:, nw:] * inv
    miss = t <= 1e-4
    miss |= u < 0
    miss |= u > 1
    np.copyto(t, np.float32(np.inf), where=miss)
    seg = t.argmin(axis=1)
    hit = np.arange(r.width) * nw + seg
    depth = t.take(hit)
    along = u.take(hit)
    along *= r.wall_length.take(seg)
    return dirs, depth, seg, along


def index_image(
    r: Renderer, x: float, y: float, heading: float, sprites: list[Sprite]
) -> tuple[np.ndarray, np.ndarray]:
    """What `Renderer.index_image` returns, computed with numpy arrays."""
    scene = r.scene
    assert scene is not None, "set_scene first"
    dirs, depth, seg, along = cast(r, x, y, heading)
    np.minimum(depth, np.float32(1e4), out=depth)

    # walls: light level and texel column per column, texel row per pixel
    size = scene.wall_texture_size
    brightness = scene.wall_brightness.take(seg)
    brightness /= 1 + np.float32(scene.attenuation) * depth
    col_base = scene.store.level(brightness)
    col_base *= size * size
    col_base += scene.wall_offsets.take(seg)
    texel_column = (along * r.wall_texels_per_m).astype(np.int32)
    texel_column &= size - 1
    col_base += texel_column
    # the texel row as a float: rows with 0 <= t < size are the wall, the rest floor or ceiling
    t = np.einsum("h,w->hw", r.rows_by_size, depth)
    t += r.wall_row_offset
    # 0 <= t < size in one pass: t is never NaN or -0.0, and the bits of non-negative floats order as the
    # floats do, while a negative float's sign bit makes it huge
    is_wall = t.view(np.uint32) < np.float32(size).view(np.uint32)
    wall_index = t.astype(np.int32)
    wall_index *= size
    wall_index += col_base[None, :]

    # floor and ceiling: the world point of each pixel as a texel (x, y) of the row's grid, in one (2, H, W)
    # array; the floor rows also look up the round's paint there
    fo_x, fo_y = scene.floor_origin
    camera = np.array([[[(x - fo_x) * r.floor_scale]], [[(y - fo_y) * r.floor_scale]]], dtype=np.float32)
    texel = np.einsum("h,kw->khw", r.row_texels, np.ascontiguousarray(dirs.T))
    split = r.split
    texel[:, :split] += camera * np.float32(0.5)
    texel[:, split:] += camera
    texel = texel.astype(np.int32)
    tiled = texel & r.tile_mask
    index = tiled[1] << r.tile_shift
    index += tiled[0]
    index += r.row_base[:, None]
    if scene.paint is not None:
        paint = scene.paint
        cell = texel[1, split:] * np.int32(paint.shape[1])
        cell += texel[0, split:]
        index[split:] += scene.paint_offsets.take(paint.take(cell, mode="clip"))
    np.copyto(index, wall_index, where=is_wall)
    for tex, box, place, base in r.place_sprites(x, y, heading, sprites):
        c0, c1, r0, r1 = (int(v) for v in box)
        left, kx, top, ky, z = place  # float64, so the texel coordinates below are float64 too
        tc = ((r.centres_x[c0:c1] - left) * kx).astype(np.int32)
        tr = ((r.centres_y[r0:r1] - top) * ky).astype(np.int32)
        np.minimum(tc, tex.width - 1, out=tc)
        np.minimum(tr, tex.height - 1, out=tr)
        mask = tex.alpha[tr[:, None], tc[None, :]]
        mask &= (depth[c0:c1] > z)[None, :]
        texels = (tr * tex.width + base)[:, None] + tc[None, :]
        np.copyto(index[r0:r1, c0:c1], texels, where=mask)
    return index, depth
