"""Small vectorised 2-D geometry: points, segments, distances and crossings. Segments are rows (ax, ay, bx, by)."""

from __future__ import annotations

import math

import numpy as np


def distance(a: np.ndarray, b: np.ndarray) -> float:
    """`float(np.linalg.norm(a - b))` of two float64 2-D points, bit for bit (the same `dot` and square root),
    without `norm`'s Python overhead: the per-step checks (reached, eaten, arrived) call it."""
    d = a - b
    return math.sqrt(d.dot(d))


def point_segment_distance(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distances (N, S) from N points (N, 2) to S segments (S, 4)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    a, b = segments[:, :2], segments[:, 2:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / length2[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def segments_cross(p: np.ndarray, q: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Whether each of N segments p→q (N, 2)/(N, 2) properly crosses each of S segments: (N, S) bools."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 2)[:, None, :]
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)[:, None, :]
    a, b = segments[None, :, :2], segments[None, :, 2:]
    d1 = _cross(q - p, a - p)
    d2 = _cross(q - p, b - p)
    d3 = _cross(b - a, p - a)
    d4 = _cross(b - a, q - a)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def segment_segment_distance(p: np.ndarray, q: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Shortest distances (N, S) between N segments p→q and S segments (0 where they cross)."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
    n = len(p)
    pq = np.concatenate([p, q], axis=1)
    ends = np.minimum(point_segment_distance(p, segments), point_segment_distance(q, segments))
    a, b = segments[:, :2], segments[:, 2:]
    # wall endpoints to the query segments, transposed back to (N, S)
    wall_ends = np.minimum(point_segment_distance(a, pq), point_segment_distance(b, pq)).T
    dist = np.minimum(ends, wall_ends)
    dist[segments_cross(p, q, segments)] = 0.0
    return dist.reshape(n, len(segments))


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of N points (N, 2) against a polygon (V, 2): (N,) bools."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x, y = points[:, 0:1], points[:, 1:2]
    xa, ya = polygon[:, 0][None], polygon[:, 1][None]
    xb, yb = np.roll(polygon[:, 0], -1)[None], np.roll(polygon[:, 1], -1)[None]
    straddles = (ya > y) != (yb > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = xa + (y - ya) * (xb - xa) / (yb - ya)
    return ((straddles & (x < x_cross)).sum(axis=1) % 2) == 1


def polyline_distance(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance (N,) from each point to a polyline (V, 2)."""
    segments = np.concatenate([polyline[:-1], polyline[1:]], axis=1)
    return point_segment_distance(points, segments).min(axis=1)
