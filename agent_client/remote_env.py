"""`RemoteEnv`: a simulator session over TCP as a Gymnasium environment, for any Gymnasium tool.

It behaves exactly like the in-process `NavigationEnv` of the simulator (a test runs one seeded script
against both and compares every return value): the same spaces (`Box(0, 255, (90, 120, 3), uint8)`,
`Discrete(4)` over the server's action names), integer `teacher_action` in info and a `teacher_action()`
method, `is_success` in the final info, the same constructor arguments (`teacher`, `label`) and reset
options (`teacher`, `label`, `time_limit`, `goal`), and the same exceptions (`ValueError`, `EpisodeOver`).
`reset(seed=s)` sends seed s; without a seed, one is drawn from the environment's own seeded generator,
so a seeded first reset makes the whole run reproducible.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agent_client.links import SimLink
from protocol import ErrorCode, ProtocolError
from protocol.errors import EpisodeOver

RESET_OPTIONS = ("teacher", "time_limit", "label", "goal")


def check_task_and_teacher(link: SimLink, task: str, teacher: str) -> None:
    """The in-process environment's errors for an unknown task or teacher mode, from the server's lists."""
    if task not in link.time_limits:
        raise ValueError(f"unknown task {task!r}; tasks are {sorted(link.time_limits)}")
    check_teacher(link, teacher)


def check_teacher(link: SimLink, teacher: str) -> None:
    """The in-process environment's error for an unknown teacher mode."""
    if teacher not in link.teacher_modes:
        raise ValueError(f"teacher mode {teacher!r} is not one of {tuple(link.teacher_modes)}")


def reset_options(link: SimLink, options: dict[str, Any] | None, teacher: str, label: bool) -> dict[str, Any]:
    """`teacher`, `label`, `time_limit` and `goal` of a reset: `options` over the constructor's defaults,
    checked with the in-process environment's errors."""
    options = dict(options or {})  # checked in the in-process environment's order
    chosen = {"teacher": options.pop("teacher", teacher)}
    check_teacher(link, chosen["teacher"])
    time_limit = options.pop("time_limit", None)
    if time_limit is not None and int(time_limit) < 1:
        raise ValueError("time_limit must be at least 1 frame")
    chosen["label"] = bool(options.pop("label", label))
    chosen["goal"] = bool(options.pop("goal", False))
    if options:
        raise ValueError(f"unknown reset options {sorted(options)}; known: {', '.join(RESET_OPTIONS)}")
    chosen["time_limit"] = None if time_limit is None else int(time_limit)
    return chosen


class RemoteEnv(gym.Env[np.ndarray, np.int64]):
    """A task played on a remote simulator server."""

    metadata = {"render_modes": ["rgb_array", "top"], "render_fps": 30}  # noqa: RUF012 - gymnasium's API

    def __init__(self, address: str, task: str = "reach_flag", *, teacher: str = "memory", label: bool = False,
                 render_mode: str | None = None) -> None:  # fmt: skip
        self.link = SimLink(address, name="remote-env")
        check_task_and_teacher(self.link, task, teacher)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.task = task
        self.teacher_mode = teacher
        self.label_default = bool(label)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, self.link.frame_shape, np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.link.actions))
        self.frame = np.zeros(self.link.frame_shape, dtype=np.uint8)
        self.over = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start a round on the server."""
        super().reset(seed=seed)
        chosen = reset_options(self.link, options, self.teacher_mode, self.label_default)
        round_seed = seed if seed is not None else int(self.np_random.integers(2**63 - 1))
        frame, info = self.link.reset(self.task, round_seed, **chosen)
        self.frame = frame.copy()
        self.over = False
        return self.frame, self._info(info)

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One action."""
        action = int(action)
        if not 0 <= action < len(self.link.actions):
            raise ValueError(
                f"action {action} is not in 0..{len(self.link.actions) - 1} ({', '.join(self.link.actions)})"
            )
        try:
            frame, reward, terminated, truncated, info = self.link.step(self.link.actions[action])
        except ProtocolError as exc:
            raise _local(exc) from None
        self.frame = frame.copy()
        self.over = bool(terminated or truncated)
        return self.frame, float(reward), terminated, truncated, self._info(info)

    def teacher_action(self) -> int:
        """The teacher's action id for the current state (one round trip)."""
        try:
            return self.link.actions.index(self.link.teacher())
        except ProtocolError as exc:
            raise _local(exc) from None

    def expert_action(self) -> int:
        """`teacher_action()`, or 0 once the round is over (see the in-process environment's)."""
        return 0 if self.over else self.teacher_action()

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        if "teacher_action" in info:
            info["teacher_action"] = self.link.actions.index(info["teacher_action"])
        return info

    def render(self) -> np.ndarray | None:
        """The frame, or the top-down view."""
        if self.render_mode == "rgb_array":
            return self.frame
        if self.render_mode == "top":
            return self.link.render_top()
        return None

    def close(self) -> None:
        """Close the session."""
        self.link.close()


def _local(exc: ProtocolError) -> Exception:
    """The exception the in-process environment raises for the same mistake."""
    if exc.code in (ErrorCode.EPISODE_OVER, ErrorCode.NOT_READY):
        return EpisodeOver("the round is over (or was never started); call reset()")
    return exc
