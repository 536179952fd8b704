"""The teachers: optimal policies that know the hidden state, as the original simulator's.

Steering rule: turn towards the next waypoint while the angle to it is at least `angle_tolerance_deg`,
else go forward; never backward. Waypoints come from a shortest path around walls and obstacles.
With no target to head for, search: turn left; after a full turn with nothing, walk somewhere new
(an L-room's inner corner, which sees both arms, or a random far spot) and turn again.

Modes:
- `memory` (the paper's): a target once seen stays known, even after it leaves the view;
- `visual`: only targets visible in the current frame count, so every label follows from the frame.
"""

from __future__ import annotations

import math

import numpy as np

from simulator_server.config import FORWARD, TURN_LEFT, TURN_RIGHT
from simulator_server.geometry import distance
from simulator_server.navigation import Planner
from simulator_server.tasks.base import Target, Task

TEACHER_MODES = ("memory", "visual")


class Teacher:
    """The teacher of one round; call `observe()` after every frame, whoever acted."""

    def __init__(self, task: Task, mode: str, rng: np.random.Generator) -> None:
        if mode not in TEACHER_MODES:
            raise ValueError(f"teacher mode {mode!r} is not one of {TEACHER_MODES}")
        self.task = task
        self.world = task.world
        self.mode = mode
        self.rng = rng
        cfg = task.config
        self.config = cfg.teacher
        self.margin = cfg.agent.radius + cfg.teacher.clearance
        self.planner = Planner(self.world.room, task.obstacles(), self.margin)
        self.tolerance = math.radians(cfg.teacher.angle_tolerance_deg)
        self.known: dict[int, np.ndarray] = {}  # memory mode: every target seen so far
        self.last_in_view: dict[int, int] = {}  # `goal_info`: the last frame each target showed in
        self.search_frames = 0
        self.explore_point: np.ndarray | None = None
        self.still_frames = 0  # frames since the agent last moved
        self.unstick = False  # visual mode: walking away from a spot where it turned a full turn
        self._last = self.world.position  # read-only, replaced by every move
        self.observe()

    def observe(self) -> None:
        """Update what the teacher knows from the current frame: targets seen (memory mode), how long it has
        searched, where it explores. Call once per frame; `action()` only reads this state."""
        if self.task.follows_path:
            return
        current = self.task.targets()
        if len(self.known) != len(current) or any(t.key not in self.known for t in current):
            keys = {t.key for t in current}
            self.known = {k: v for k, v in self.known.items() if k in keys}
            if self.mode == "memory":
                for target in current:
                    if target.key not in self.known and self._visible(target):
                        self.known[target.key] = target.position
        p = self.world.position
        moved = p is not self._last and (p[0] != self._last[0] or p[1] != self._last[1])
        self._last = p
        self.still_frames = 0 if moved else self.still_frames + 1
        if self.unstick:
            if distance(self.explore_point, p) < 0.4 or self.still_frames >= self.config.explore_after_turns:
                self.unstick, self.explore_point, self.still_frames = False, None, 0
            return
        if self._pool():
            self.search_frames = 0
            self.explore_point = None
            # A visual teacher whose way round an obstacle leads out of view of its target loses it, turns a
            # full turn, sees it again, and would do so for ever: after a full turn in place, walk elsewhere.
            if self.mode == "visual" and self.still_frames >= self.config.explore_after_turns:
                self.explore_point, self.unstick, self.still_frames = self._pick_explore_point(p), True, 0
            return
        self.search_frames += 1
        if self.explore_point is not None and distance(self.explore_point, p) < 0.4:
            self.explore_point = None
            self.search_frames = 0  # arrived: look around again
        if self.explore_point is None and self.search_frames >= self.config.explore_after_turns:
            self.explore_point = self._pick_explore_point(p)

    @property
    def searching(self) -> bool:
        """True while the teacher has no target to head for (it turns in place or walks somewhere to look)."""
        return not self.task.follows_path and (self.unstick or not self._pool())

    def _visible(self, target: Target) -> bool:
        return self.world.visible(target.position, target.half_width, target.on_floor)

    def _pool(self) -> list[np.ndarray]:
        if self.mode == "memory":
            return list(self.known.values())
        return [t.position for t in self.task.targets() if self._visible(t)]

    def action(self) -> int:
        """The teacher's action for the current state (an id into `ACTIONS`). A pure query: any number of
        calls between two `observe()`s give the same action."""
        return self.plan()[0]

    def plan(self) -> tuple[int, np.ndarray | None]:
        """`action()` and the position of the target it heads for: the one with the shortest route of those
        it knows (memory) or sees (visual); None while it searches, and on tasks that follow a path."""
        p = self.world.position
        if self.task.follows_path:
            return self.steer(self.task.path_waypoint()), None
        if self.unstick:
            return self.steer(self.planner.route(p, self.explore_point)[0]), None
        pool = self._pool()
        if pool:
            routes = [self.planner.route(p, goal) for goal in pool]
            best = min(range(len(pool)), key=lambda i: routes[i][1])
            return self.steer(routes[best][0]), pool[best]
        if self.explore_point is None:
            return TURN_LEFT, None
        return self.steer(self.planner.route(p, self.explore_point)[0]), None

    def goal_info(self, goal: np.ndarray | None, frame: int) -> dict[str, float | int | bool] | None:
        """What labelled infos say of `plan()`'s target at the round's `frame`: its straight-line `distance`
        (m) from the agent, its `bearing` (radians in [-pi, pi) from the agent's heading, positive to the left:
        the angle `steer` turns by), whether it shows in the frame (`in_view`, the teachers' one-row rule) and for how
        many frames it has not (`unseen_frames`: 0 in view, None if never; counted over the frames this was
        called for, so call it every frame of a labelled round); None for no target.

        Only the memory mode's known targets are checked each frame (a target is known from a frame that
        shows it); a visual teacher's target is in view by definition."""
        if self.mode == "memory":
            for target in self.task.targets():
                if target.key in self.known and self._visible(target):
                    self.last_in_view[target.key] = frame
        if goal is None:
            return None
        where = {"distance": distance(goal, self.world.position), "bearing": self.bearing(goal)}
        if self.mode != "memory":
            return {**where, "in_view": True, "unseen_frames": 0}
        key = next((k for k, v in self.known.items() if v is goal or np.array_equal(v, goal)), None)
        seen = self.last_in_view.get(key) if key is not None else None
        return {**where, "in_view": seen == frame, "unseen_frames": None if seen is None else frame - seen}

    def bearing(self, point: np.ndarray) -> float:
        """The angle (radians, [-pi, pi)) from the agent's heading to `point`, positive to the left."""
        d = point - self.world.position
        return float((math.atan2(d[1], d[0]) - self.world.heading + math.pi) % (2 * math.pi) - math.pi)

    def steer(self, waypoint: np.ndarray) -> int:
        """The original steering rule towards `waypoint`."""
        angle = self.bearing(waypoint)
        if abs(angle) >= self.tolerance:
            return TURN_LEFT if angle > 0 else TURN_RIGHT
        return FORWARD

    def _pick_explore_point(self, p: np.ndarray) -> np.ndarray:
        room = self.world.room
        corners = [v + b * self.margin * 2.5 for v, b in zip(room.reflex, room.reflex_bisectors, strict=True)]
        corners = [c for c in corners if room.clearance(c)[0] >= self.margin and np.linalg.norm(c - p) > 1.0]
        if corners:
            return corners[0]
        x0, y0, x1, y1 = room.bounds
        far = max(2.0, 0.4 * max(x1 - x0, y1 - y0))
        avoid = [(c, r + self.margin) for c, r in self.task.obstacles()] + [(p, far)]
        try:
            return room.sample_point(self.rng, margin=self.margin + 0.3, avoid=avoid, tries=200)
        except RuntimeError:
            return room.sample_point(self.rng, margin=self.margin + 0.3)
