"""`RemoteEnv`: a simulator session over TCP as a Gymnasium environment, for any Gymnasium tool.

Same spaces as the in-process environment: `Box(0, 255, (90, 120, 3), uint8)` and `Discrete(4)` over
the server's action names. `reset(seed=s)` sends seed s; without a seed, one is drawn from the
environment's own seeded generator, so a seeded first reset makes the whole run reproducible.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agent_client.links import SimLink


class RemoteEnv(gym.Env[np.ndarray, np.int64]):
    """A task played on a remote simulator server."""

    metadata = {"render_modes": ["rgb_array", "top"], "render_fps": 30}  # noqa: RUF012 - gymnasium's API

    def __init__(self, address: str, task: str = "reach_flag", *, teacher: str = "memory",
                 render_mode: str | None = None) -> None:  # fmt: skip
        self.link = SimLink(address, name="remote-env")
        if task not in self.link.time_limits:
            raise ValueError(f"unknown task {task!r}; the server has {sorted(self.link.time_limits)}")
        self.task = task
        self.teacher_mode = teacher
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, self.link.frame_shape, np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.link.actions))
        self.frame = np.zeros(self.link.frame_shape, dtype=np.uint8)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start a round on the server."""
        super().reset(seed=seed)
        round_seed = seed if seed is not None else int(self.np_random.integers(2**63 - 1))
        frame, info = self.link.reset(self.task, round_seed, teacher=self.teacher_mode, **(options or {}))
        self.frame = frame.copy()
        return self.frame, info

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One action."""
        frame, reward, terminated, truncated, info = self.link.step(self.link.actions[int(action)])
        self.frame = frame.copy()
        return self.frame, float(reward), terminated, truncated, info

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
