"""follow_line: walk along the painted band, in the direction of its arrows, to the flag at its end."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulator_server.geometry import polyline_distance
from simulator_server.rooms import make_room
from simulator_server.tasks.base import Outcome, Target, Task


class FollowLine(Task):
    """Follow the band without leaving it.

    | | |
    |---|---|
    | room | rectangle, sides 8–20 m |
    | floor | a yellow band 1 m wide: three straight segments (2.5–6 m), two 90° turns, blue chevrons every |
    | | metre pointing the way |
    | objects | a red flag at the band's end |
    | start | on the band's start, facing along it (±10°) |
    | success | reaching the flag: reward +1, terminated |
    | failure | the agent's centre leaves the band: reward −1, terminated; or the time limit |
    | teacher | pure pursuit of the band's centre line (3° dead band): it steers for the point 0.9 m along the |
    | | line ahead of its projection, pushed on until it is at least 0.8 m from the agent, beyond the nearest |
    | | floor the camera shows (0.75 m): the point it steers by is on the floor, not under the frame |
    | time limit | 250 frames (the teacher's longest of 1,000 rounds, 224, rounded up) |

    The original simulator's teacher drove to the band's corner spots in turn and turned on the spot; at a
    corner the next segment is then beside the agent, out of the frame, so its turn could not be learnt from
    the frame. Ours turns while the next segment is ahead and in view, cutting corners by at most 0.37 m.

    Version history: v1, the world's second version (camera at 0.4 m looking 6° down, so the band shows
    from 0.75 m instead of 2.9 m; the teacher pursues a visible point instead of a point 0.5 m along the
    line); v0, the first.
    """

    name = "follow_line"
    gym_name = "FollowLine"
    time_limit = 250
    follows_path = True

    @dataclass(frozen=True)
    class Params:
        """The band, its marks and the teacher's pursuit distance."""

        band_width: float = 1.0
        segment_min: float = 2.5
        segment_max: float = 6.0
        room_min_side: float = 8.0
        pursuit: float = 0.9  # metres along the line from the agent's projection to the point steered by
        min_distance: float = 0.8  # from the agent to that point: beyond the nearest visible floor (0.75 m)
        line_colour: tuple[int, int, int] = (235, 225, 120)
        arrow_colour: tuple[int, int, int] = (40, 90, 200)
        arrow_spacing: float = 1.0

    def generate(self, rng: np.random.Generator) -> None:
        """A room, the band with its arrows, the flag at its end, the agent at its start."""
        p = self.params
        half = p.band_width / 2
        for attempt in range(200):
            # a few lines per room before drawing another room: rooms cost more than lines
            if attempt % 10 == 0:
                room = make_room(rng, self.config.room, min_side=max(p.room_min_side, self.config.room.min_side),
                                 allow_l=False)  # fmt: skip
            start = room.sample_point(rng, margin=half + 0.7)
            angle = rng.uniform(0, 2 * math.pi)
            points = [start]
            for i in range(3):
                if i:
                    angle += math.pi / 2 * (1 if rng.random() < 0.5 else -1)
                length = rng.uniform(p.segment_min, p.segment_max)
                points.append(points[-1] + length * np.array([math.cos(angle), math.sin(angle)]))
            line = np.array(points)
            # The room is convex, so the band is clear of the walls if its corners are.
            if (room.clearance(line) >= half + 0.7).all():
                break
        else:
            raise RuntimeError("could not fit a line in 20 rooms; segment_max is too large for the rooms")
        self.line = line
        self.world.build(rng, room)
        seg = np.diff(line, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self._paint(half)
        self.flag = self.world.add_object("flag", line[-1], 0.05, (220, 30, 30))
        heading = math.atan2(seg[0, 1], seg[0, 0]) + math.radians(rng.uniform(-10, 10))
        self.world.place_agent(line[0], heading)

    def _paint(self, half: float) -> None:
        p = self.params
        for a, d, length in zip(self.line[:-1], self.seg_dir, self.seg_len, strict=True):
            b = a + d * length
            lo, hi = np.minimum(a, b) - half - 0.1, np.maximum(a, b) + half + 0.1

            def layers(xs: np.ndarray, ys: np.ndarray, a: np.ndarray = a, d: np.ndarray = d,
                       length: float = float(length)) -> list:  # fmt: skip
                along = (xs - a[0]) * d[0] + (ys - a[1]) * d[1]
                signed = (xs - a[0]) * -d[1] + (ys - a[1]) * d[0]
                # the band: within `half` of the segment (a rectangle and two round caps)
                beyond = along - np.clip(along, 0.0, length)
                band = beyond * beyond + signed * signed <= half * half
                # a V every `arrow_spacing` metres from 0.7 m on, its tip 0.15 m ahead of its centre
                across = np.abs(signed)
                shifted = along - 0.7 - 0.15 + 0.6 * across
                k = np.rint(shifted / p.arrow_spacing)
                centre = 0.7 + k * p.arrow_spacing
                arrows = (np.abs(shifted - k * p.arrow_spacing) < 0.06) & (across < 0.3) & (k >= 0)
                arrows &= (centre < length - 0.5) & (along > centre - 0.5)
                return [(band, p.line_colour), (arrows, p.arrow_colour)]

            self.world.paint_layers((lo[0], lo[1], hi[0], hi[1]), layers)

    def targets(self) -> list[Target]:
        """The flag at the band's end."""
        return [Target(0, self.flag.position, 0.25)]

    def path_waypoint(self) -> np.ndarray:
        """The point the teacher steers by: `pursuit` metres along the centre line ahead of the agent's
        projection on it, pushed further along while it is nearer to the agent than `min_distance` (so it is
        never under the frame's bottom edge); the line's end (the flag) once that is nearer."""
        p = self.world.position
        rel = p[None, :] - self.line[:-1]
        t = np.clip((rel * self.seg_dir).sum(axis=1), 0, self.seg_len)
        closest = self.line[:-1] + t[:, None] * self.seg_dir
        i = int(np.linalg.norm(closest - p, axis=1).argmin())
        ahead = np.arange(self.cum[i] + t[i] + self.params.pursuit, self.cum[-1], 0.02)
        if not len(ahead):
            return self.line[-1].copy()
        j = np.clip(np.searchsorted(self.cum, ahead, side="right") - 1, 0, len(self.seg_len) - 1)
        points = self.line[j] + (ahead - self.cum[j])[:, None] * self.seg_dir[j]
        far = np.nonzero(np.hypot(points[:, 0] - p[0], points[:, 1] - p[1]) >= self.params.min_distance)[0]
        return points[far[0]] if len(far) else self.line[-1].copy()

    def evaluate(self) -> Outcome:
        """Success at the flag, failure off the band."""
        if self.reached(self.flag.position, self.flag.radius):
            return Outcome(self.config.rewards.success, terminated=True, success=True, events=["reached_flag"])
        if polyline_distance(self.world.position[None], self.line)[0] > self.params.band_width / 2:
            return Outcome(self.config.rewards.failure, terminated=True, events=["left_line"])
        return Outcome()
