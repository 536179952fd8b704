"""Randomised rooms: a rectangle, or an L cut from one, as a counter-clockwise polygon of walls."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from simulator_server.config import RoomConfig
from simulator_server.geometry import point_in_polygon, point_segment_distance


@dataclass(frozen=True)
class Room:
    """A room: its polygon (V, 2), walls (V, 4) as polygon edges, and the reflex (inner) corners."""

    polygon: np.ndarray
    walls: np.ndarray
    reflex: np.ndarray  # (R, 2) vertices where the wall juts into the room (L-rooms have one)
    reflex_bisectors: np.ndarray  # (R, 2) unit vectors from each reflex vertex into the room

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1)."""
        lo, hi = self.polygon.min(axis=0), self.polygon.max(axis=0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    @property
    def inward_normals(self) -> np.ndarray:
        """(V, 2) unit normals of the walls, pointing into the room."""
        d = self.walls[:, 2:] - self.walls[:, :2]
        n = np.stack([-d[:, 1], d[:, 0]], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @cached_property
    def convex(self) -> bool:
        """Whether the room has no reflex corner (rectangles)."""
        return len(self.reflex) == 0

    @cached_property
    def _wall_lines(self) -> tuple[np.ndarray, np.ndarray]:
        normals = self.inward_normals
        return normals, (normals * self.walls[:, :2]).sum(axis=1)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point to the nearest wall, negative outside the room."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if self.convex:
            # inside a convex room the nearest wall point is on the nearest wall line: no segment clipping
            normals, offsets = self._wall_lines
            return (points @ normals.T - offsets).min(axis=1)
        d = point_segment_distance(points, self.walls).min(axis=1)
        return np.where(point_in_polygon(points, self.polygon), d, -d)

    def sample_point(
        self,
        rng: np.random.Generator,
        margin: float,
        avoid: list[tuple[np.ndarray, float]] | None = None,
        tries: int = 1000,
    ) -> np.ndarray:
        """A uniform random point at least `margin` from every wall and outside every `(centre, radius)`."""
        x0, y0, x1, y1 = self.bounds
        for _ in range(tries):
            p = np.array([rng.uniform(x0 + margin, x1 - margin), rng.uniform(y0 + margin, y1 - margin)])
            if self.clearance(p)[0] < margin:
                continue
            if avoid and any(np.linalg.norm(p - c) < r for c, r in avoid):
                continue
            return p
        raise RuntimeError(f"no free point with margin {margin} m after {tries} tries; the room is too crowded")


def make_room(
    rng: np.random.Generator,
    config: RoomConfig,
    *,
    min_side: float | None = None,
    max_side: float | None = None,
    allow_l: bool = True,
) -> Room:
    """Draw a room: sides in [min_side, max_side], an L-shape with `config.l_shape_probability`."""
    lo = config.min_side if min_side is None else min_side
    hi = config.max_side if max_side is None else max_side
    w, h = rng.uniform(lo, hi), rng.uniform(lo, hi)
    l_shaped = allow_l and rng.random() < config.l_shape_probability and min(w, h) >= 2 * config.min_arm
    if l_shaped:
        cw = rng.uniform(max(0.3 * w, config.min_arm * 0.5), w - config.min_arm)
        ch = rng.uniform(max(0.3 * h, config.min_arm * 0.5), h - config.min_arm)
        polygon = np.array([[0, 0], [w, 0], [w, h - ch], [w - cw, h - ch], [w - cw, h], [0, h]], dtype=np.float64)
        flip_x, flip_y = rng.random() < 0.5, rng.random() < 0.5
        if flip_x:
            polygon[:, 0] = w - polygon[:, 0]
        if flip_y:
            polygon[:, 1] = h - polygon[:, 1]
        if flip_x != flip_y:  # one mirror reverses the winding
            polygon = polygon[::-1].copy()
    else:
        polygon = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64)
    return room_from_polygon(polygon)


def room_from_polygon(polygon: np.ndarray) -> Room:
    """Build a Room from a simple counter-clockwise polygon."""
    polygon = np.asarray(polygon, dtype=np.float64)
    walls = np.concatenate([polygon, np.roll(polygon, -1, axis=0)], axis=1)
    prev_dir = polygon - np.roll(polygon, 1, axis=0)
    next_dir = np.roll(polygon, -1, axis=0) - polygon
    turn = prev_dir[:, 0] * next_dir[:, 1] - prev_dir[:, 1] * next_dir[:, 0]
    reflex_idx = np.nonzero(turn < 0)[0]  # a right turn on a counter-clockwise polygon
    bisectors = []
    for i in reflex_idx:
        a = -prev_dir[i] / np.linalg.norm(prev_dir[i])
        b = next_dir[i] / np.linalg.norm(next_dir[i])
        v = -(a + b)  # the interior side of a reflex corner is opposite the two edges
        bisectors.append(v / np.linalg.norm(v))
    return Room(
        polygon=polygon,
        walls=walls,
        reflex=polygon[reflex_idx].reshape(-1, 2),
        reflex_bisectors=np.array(bisectors, dtype=np.float64).reshape(-1, 2),
    )
