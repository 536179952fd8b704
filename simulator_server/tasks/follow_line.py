"""follow_line: walk along the painted band, in the direction of its arrows, to the flag at its end.

| | |
|---|---|
| room | rectangle, sides 8–20 m |
| floor | a band 1 m wide: three straight segments (2.5–6 m), two 90° turns, chevrons pointing the way |
| objects | a red flag at the band's end |
| start | on the band's start, facing along it (±10°) |
| success | reaching the flag: reward +1, terminated |
| failure | the agent's centre leaves the band: reward −1, terminated; or the time limit |
| teacher | pure pursuit of the band's centre line, `line_lookahead` ahead |
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from simulator_server.geometry import polyline_distance
from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task
from simulator_server.textures import ARROW_COLOUR, LINE_COLOUR


class FollowLine(Task):
    """Follow the band without leaving it."""

    name = "follow_line"
    follows_path = True

    def generate(self, rng: np.random.Generator) -> None:
        """A room, the band with its arrows, the flag at its end, the agent at its start."""
        cfg = self.config.task
        half = cfg.band_width / 2
        for _ in range(200):
            room = make_room(rng, self.config.room, min_side=max(8.0, self.config.room.min_side), allow_l=False)
            start = room.sample_point(rng, margin=half + 0.7)
            angle = rng.uniform(0, 2 * math.pi)
            points = [start]
            for i in range(3):
                if i:
                    angle += math.pi / 2 * (1 if rng.random() < 0.5 else -1)
                length = rng.uniform(cfg.band_segment_min, cfg.band_segment_max)
                points.append(points[-1] + length * np.array([math.cos(angle), math.sin(angle)]))
            line = np.array(points)
            # The room is convex, so the band is clear of the walls if its corners are.
            if (room.clearance(line) >= half + 0.7).all():
                break
        else:
            raise RuntimeError("could not fit a line in 200 rooms; band_segment_max is too large for the rooms")
        self.line = line
        self.world.build(rng, room)
        self._paint(line, half)
        self.flag = self.world.add_object("flag", line[-1], 0.05, (220, 30, 30))
        first = line[1] - line[0]
        heading = math.atan2(first[1], first[0]) + math.radians(rng.uniform(-10, 10))
        self.world.place_agent(line[0], heading)
        seg = np.diff(line, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])

    def _paint(self, line: np.ndarray, half: float) -> None:
        lo, hi = line.min(axis=0) - half - 0.1, line.max(axis=0) + half + 0.1
        region = (lo[0], lo[1], hi[0], hi[1])

        def band(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            points = np.stack([xs.ravel(), ys.ravel()], axis=1)
            return (polyline_distance(points, line) <= half).reshape(xs.shape), LINE_COLOUR

        self.world.paint_floor(region, band)

        def chevrons(xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            mask = np.zeros(xs.shape, dtype=bool)
            for a, b in itertools.pairwise(line):
                d = (b - a) / np.linalg.norm(b - a)
                n = np.array([-d[1], d[0]])
                length = float(np.linalg.norm(b - a))
                along = (xs - a[0]) * d[0] + (ys - a[1]) * d[1]
                across = (xs - a[0]) * n[0] + (ys - a[1]) * n[1]
                for centre in np.arange(0.7, length - 0.5, 1.0):
                    # a V whose tip points along d
                    v = along - (centre + 0.15 - 0.6 * np.abs(across))
                    mask |= (np.abs(v) < 0.06) & (np.abs(across) < 0.3) & (along > centre - 0.5)
            return mask, ARROW_COLOUR

        self.world.paint_floor(region, chevrons)

    def targets(self) -> list[Target]:
        """The flag at the band's end."""
        return [Target(0, self.flag.position, 0.25)]

    def path_waypoint(self) -> np.ndarray:
        """The point `line_lookahead` ahead of the agent's projection on the centre line."""
        p = self.world.position
        rel = p[None, :] - self.line[:-1]
        t = np.clip((rel * self.seg_dir).sum(axis=1), 0, self.seg_len)
        closest = self.line[:-1] + t[:, None] * self.seg_dir
        i = int(np.linalg.norm(closest - p, axis=1).argmin())
        s = min(self.cum[i] + t[i] + self.config.teacher.line_lookahead, self.cum[-1])
        j = min(int(np.searchsorted(self.cum, s, side="right")) - 1, len(self.seg_len) - 1)
        return self.line[j] + (s - self.cum[j]) * self.seg_dir[j]

    def evaluate(self) -> Outcome:
        """Success at the flag, failure off the band."""
        if self.reached(self.flag.position, self.flag.radius):
            return Outcome(self.config.rewards.success, terminated=True, success=True, events=["reached_flag"])
        if polyline_distance(self.world.position[None], self.line)[0] > self.config.task.band_width / 2:
            return Outcome(self.config.rewards.failure, terminated=True, events=["left_line"])
        return Outcome()
