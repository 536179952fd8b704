"""Frames of several worlds in one set of numpy calls: one cast and one gather for the batch, not N.

`render_batch(worlds)` gives exactly the frames each world's own `render()` gives (a test compares them),
for worlds that share one camera: their walls are padded to the batch's largest room (degenerate walls
that no ray hits), rays, depths, texel indices and light levels are computed as (N, H, W) arrays, and all
frames are gathered from the process's one texture store at once. Only sprites (a few per world) and the
floor paint of worlds that have it are drawn world by world. Numpy's fixed cost per call (~1-2 µs, a few
dozen calls a frame) is then paid once per batch instead of once per world.
"""

from __future__ import annotations

import numpy as np

from simulator_server.raycast import packed_to_rgb
from simulator_server.world import World


def render_batch(worlds: list[World]) -> np.ndarray:
    """The first-person frames (N, H, W, 3) of `worlds` (same camera), as `World.render()` draws them."""
    if not worlds:
        raise ValueError("render_batch needs at least one world")
    renderers = []
    for world in worlds:
        world.prepare()
        renderers.append(world.renderer)
    r0 = renderers[0]
    if any(r.camera != r0.camera or r.wall_height != r0.wall_height for r in renderers):
        raise ValueError("render_batch needs worlds with one camera and wall height")
    n, w, h, split = len(worlds), r0.width, r0.height, r0.split
    poses = np.array([[*world.position, world.heading] for world in worlds], dtype=np.float64)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])

    # rays: (N, W, 2), as Renderer.cast computes them
    offsets = r0.column_offsets[None, :]
    dirs = np.empty((n, w, 2), dtype=np.float32)
    np.multiply(offsets, s.astype(np.float32)[:, None], out=dirs[:, :, 0])
    dirs[:, :, 0] += c.astype(np.float32)[:, None]
    np.multiply(offsets, (-c).astype(np.float32)[:, None], out=dirs[:, :, 1])
    dirs[:, :, 1] += s.astype(np.float32)[:, None]

    # walls padded to the largest room: a zero-length wall far away is never hit
    most = max(len(r.wall_e) for r in renderers)
    wall_a = np.full((n, most, 2), 1e6, dtype=np.float32)
    wall_e = np.zeros((n, most, 2), dtype=np.float32)
    length = np.ones((n, most), dtype=np.float32)
    offsets_w = np.zeros((n, most), dtype=np.int32)
    bright = np.zeros((n, most), dtype=np.float32)
    for i, r in enumerate(renderers):
        k = len(r.wall_e)
        wall_a[i, :k], wall_e[i, :k], length[i, :k] = r.wall_a, r.wall_e, r.wall_length
        offsets_w[i, :k], bright[i, :k] = r.scene.wall_offsets, r.scene.wall_brightness
    ap = wall_a - poses[:, None, :2].astype(np.float32)
    # cross(d, e) and cross(a - p, d) per world as one small matmul of exactly the single-world shapes: BLAS
    # picks its kernel by shape, and the last bit of a depth decides a pixel at a wall's edge now and then
    denom = np.zeros((n, w, most), dtype=np.float32)
    u_num = np.zeros((n, w, most), dtype=np.float32)
    for i, r in enumerate(renderers):
        k = len(r.wall_e)
        mi = np.empty((2, 2 * k), dtype=np.float32)
        mi[0, :k], mi[1, :k] = r.wall_e[:, 1], -r.wall_e[:, 0]
        mi[0, k:], mi[1, k:] = -ap[i, :k, 1], ap[i, :k, 0]
        prod = dirs[i] @ mi
        denom[i, :, :k], u_num[i, :, :k] = prod[:, :k], prod[:, k:]
    inv = np.float32(1.0) / np.where(denom == 0, np.float32(1e-30), denom)
    t = (ap[:, :, 0] * wall_e[:, :, 1] - ap[:, :, 1] * wall_e[:, :, 0])[:, None, :] * inv
    u = u_num * inv
    t[(t <= 1e-4) | (u < 0) | (u > 1)] = np.inf
    seg = t.argmin(axis=2)
    depth = np.take_along_axis(t, seg[:, :, None], axis=2)[:, :, 0]
    along = np.take_along_axis(u, seg[:, :, None], axis=2)[:, :, 0] * np.take_along_axis(length, seg, axis=1)
    np.minimum(depth, np.float32(1e4), out=depth)

    # walls: light level and texel column per column, texel row per pixel
    store = r0.scene.store
    size = r0.scene.wall_texture_size
    attenuation = np.array([r.scene.attenuation for r in renderers], dtype=np.float32)[:, None]
    level = store.level(np.take_along_axis(bright, seg, axis=1) / (1 + attenuation * depth))
    col_base = (
        np.take_along_axis(offsets_w, seg, axis=1)
        + level * (size * size)
        + ((along * r0.wall_texels_per_m).astype(np.int32) & (size - 1))
    )
    t_row = np.einsum("h,nw->nhw", r0.rows_by_size, depth)
    t_row += r0.wall_row_offset
    is_wall = t_row.view(np.uint32) < r0.wall_size_bits  # 0 <= t < size, as Renderer.index_image tests it
    wall_index = t_row.astype(np.int32)
    wall_index *= size
    wall_index += col_base[:, None, :]

    # floor and ceiling, as Renderer.index_image: the texel (x, y) of each pixel on its row's grid, (N, 2, H, W);
    # every world's tiles have the same size (textures.TILE), so one mask and shift serve all
    scale = r0.floor_scale
    origin = np.array([r.scene.floor_origin for r in renderers], dtype=np.float64)
    # as the single-world path rounds it: the offset to float32 first, then the float32 product
    camera = np.stack([(poses[:, k] - origin[:, k]).astype(np.float32) * scale for k in (0, 1)], axis=1)
    camera = camera[:, :, None, None]
    texel = np.einsum("h,nkw->nkhw", r0.row_texels, np.ascontiguousarray(dirs.transpose(0, 2, 1)))
    texel[:, :, :split] += camera * np.float32(0.5)
    texel[:, :, split:] += camera
    texel = texel.astype(np.int32)
    tiled = texel & r0.tile_mask
    index = tiled[:, 1] << r0.tile_shift
    index += tiled[:, 0]
    for i, r in enumerate(renderers):  # world by world: the loop costs less than a broadcast (N, H, 1) add
        index[i] += r.row_base_image
        paint = r.scene.paint
        if paint is not None:
            cell = texel[i, 1, split:] * np.int32(paint.shape[1])
            cell += texel[i, 0, split:]
            index[i, split:] += r.scene.paint_offsets.take(paint.take(cell, mode="clip"))
    np.copyto(index, wall_index, where=is_wall)
    for i, (world, r) in enumerate(zip(worlds, renderers, strict=True)):
        if world.sprites:
            r._draw_sprites(index[i], depth[i], float(poses[i, 0]), float(poses[i, 1]), world.heading, world.sprites)
    packed = store.data.take(index.reshape(n * h, w), mode="clip")
    return packed_to_rgb(packed).reshape(n, h, w, 3)
