"""Shortest paths around walls and round obstacles, on a small visibility graph.

Nodes sit just off every reflex corner of the room and around every obstacle; an edge exists where the
agent's body, with its clearance, fits along the straight line. A query from the agent's position asks
which nodes it sees, and takes the one with the least `distance to it + distance from it to the goal`.
"""

from __future__ import annotations

import heapq

import numpy as np

from simulator_server.geometry import point_segment_distance, segment_segment_distance
from simulator_server.rooms import Room


class Planner:
    """Visibility-graph planner for one round. Obstacles are `(centre, radius)` the body must not enter."""

    def __init__(self, room: Room, obstacles: list[tuple[np.ndarray, float]], margin: float) -> None:
        self.room = room
        self.margin = margin  # agent radius + clearance
        self.circles = np.array([[c[0], c[1], r] for c, r in obstacles], dtype=np.float64).reshape(-1, 3)
        nodes = [v + b * margin * 1.6 for v, b in zip(room.reflex, room.reflex_bisectors, strict=True)]
        for cx, cy, r in self.circles:
            for angle in np.arange(8) * np.pi / 4:
                nodes.append(np.array([cx, cy]) + (r + margin) * 1.25 * np.array([np.cos(angle), np.sin(angle)]))
        nodes_arr = np.array(nodes, dtype=np.float64).reshape(-1, 2)
        if len(nodes_arr):
            free = room.clearance(nodes_arr) >= margin
            if len(self.circles):
                d = np.linalg.norm(nodes_arr[:, None] - self.circles[None, :, :2], axis=2)
                free &= (d >= self.circles[None, :, 2] + margin).all(axis=1)
            nodes_arr = nodes_arr[free]
        self.nodes = nodes_arr
        n = len(self.nodes)
        self.edges = np.zeros((n, n), dtype=bool)
        if n:
            i, j = np.triu_indices(n, k=1)
            ok = self.clear(self.nodes[i], self.nodes[j], margin)
            self.edges[i[ok], j[ok]] = True
            self.edges |= self.edges.T
        self._to_goal: dict[tuple[float, float], np.ndarray] = {}

    def clear(self, p: np.ndarray, q: np.ndarray, margin: float | np.ndarray) -> np.ndarray:
        """Whether the body fits along each segment p→q (N, 2) with `margin` to walls and obstacles."""
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2)
        margin = np.broadcast_to(np.asarray(margin, dtype=np.float64), (len(p),))
        ok = (segment_segment_distance(p, q, self.room.walls) >= margin[:, None] - 1e-9).all(axis=1)
        if len(self.circles):
            # distance from each circle centre to each query segment
            d = point_segment_distance(self.circles[:, :2], np.concatenate([p, q], axis=1)).T
            ok &= (d >= self.circles[None, :, 2] + margin[:, None] - 1e-9).all(axis=1)
        return ok

    def _local_margin(self, p: np.ndarray) -> float:
        """The margin for edges leaving p: relaxed when the agent already stands closer than that to something."""
        m = min(self.margin, float(self.room.clearance(p)[0]) - 1e-3)
        if len(self.circles):
            gaps = np.linalg.norm(self.circles[:, :2] - p, axis=1) - self.circles[:, 2]
            m = min(m, float(gaps.min()) - 1e-3)
        return max(m, 0.0)

    def _distances_to(self, goal: np.ndarray) -> np.ndarray:
        key = (round(float(goal[0]), 6), round(float(goal[1]), 6))
        cached = self._to_goal.get(key)
        if cached is not None:
            return cached
        n = len(self.nodes)
        dist = np.full(n, np.inf)
        if n:
            seen = self.clear(self.nodes, np.repeat(goal[None], n, axis=0), self._local_margin(goal))
            direct = np.linalg.norm(self.nodes - goal, axis=1)
            heap = [(float(direct[i]), int(i)) for i in np.nonzero(seen)[0]]
            heapq.heapify(heap)
            while heap:
                d, i = heapq.heappop(heap)
                if d >= dist[i]:
                    continue
                dist[i] = d
                for j in np.nonzero(self.edges[i])[0]:
                    nd = d + float(np.linalg.norm(self.nodes[i] - self.nodes[j]))
                    if nd < dist[j]:
                        heapq.heappush(heap, (nd, int(j)))
        self._to_goal[key] = dist
        return dist

    def route(self, p: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, float]:
        """The next waypoint from p towards goal, and the path length; the goal itself if nothing is known."""
        p = np.asarray(p, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        margin = self._local_margin(p)
        if self.clear(p, goal, min(margin, self._local_margin(goal)))[0]:
            return goal, float(np.linalg.norm(goal - p))
        to_goal = self._distances_to(goal)
        if len(self.nodes):
            seen = self.clear(np.repeat(p[None], len(self.nodes), axis=0), self.nodes, margin)
            cost = np.where(seen, np.linalg.norm(self.nodes - p, axis=1) + to_goal, np.inf)
            best = int(cost.argmin())
            if np.isfinite(cost[best]):
                return self.nodes[best], float(cost[best])
        return goal, float(np.linalg.norm(goal - p)) * 10  # no known route: head straight, cost it high
