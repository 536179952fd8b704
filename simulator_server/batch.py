"""Frames of several worlds into one (N, H, W, 3) array.

Each frame is written in place by its world's renderer (`Renderer.render(out=...)`): the compiled kernels
cost the same per frame whether called once or N times in a row, so no padding of rooms to one shape or
batched numpy is needed. (A batched numpy formulation, one cast and one gather for N worlds, was measured
here before the kernels: it spread numpy's per-call cost but lost as much to N worlds' textures missing
the cache, 0.95-1.27x one world.)
"""

from __future__ import annotations

import numpy as np

from simulator_server.world import World


def render_batch(worlds: list[World]) -> np.ndarray:
    """The first-person frames (N, H, W, 3) of `worlds` (same camera), exactly as `World.render()` draws them."""
    if not worlds:
        raise ValueError("render_batch needs at least one world")
    r0 = worlds[0].renderer
    if any(w.renderer.camera != r0.camera or w.renderer.wall_height != r0.wall_height for w in worlds):
        raise ValueError("render_batch needs worlds with one camera and wall height")
    frames = np.empty((len(worlds), r0.height, r0.width, 3), dtype=np.uint8)
    for world, out in zip(worlds, frames, strict=True):
        world.render(out=out)
    return frames
