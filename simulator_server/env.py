"""`NavigationEnv`: one task as a Gymnasium environment. The TCP server drives this same class.

| | |
|---|---|
| observation | `Box(0, 255, (H, W, 3), uint8)`: the first-person frame (default 90 × 120) |
| actions | `Discrete(4)`: 0 `forward` (0.10 m), 1 `backward`, 2 `turn_left` (+3°), 3 `turn_right` (−3°) |
| reward | the task's (+1 success, −1 failure, +1 per disk) plus `collision` (−0.05) per blocked move |
| terminated | success or failure |
| truncated | the task's time limit in frames (`options={"time_limit": n}` overrides it for a round) |
| info | `task`, `success`, `score`, `collisions`, `frames`, `pose` {x, y, heading_deg}, `events`; |
| | with `label=True`: `teacher_action` (the teacher's action id for the new state) and `teacher_searching` |
| | (it knows no target to head for); with `options={"goal": True}` too, `teacher_goal` (its target: |
| | {`distance` m, `bearing` rad, `in_view`, `unseen_frames`}; absent while it searches); |
| | `is_success` in the final step's info of tasks that have success (Stable-Baselines3 reads it) |
| make | `gymnasium.make("simulator_server:ActiveNav/ReachFlag-v1", label=True, teacher="visual")`; `FollowLine`, |
| | `ReachCorrectObject`, `EatDisks`; each task's rules are the docstring of its env class |
| render modes | `rgb_array` (the first-person frame), `top` (a fixed-size top-down view with the trajectory) |

`reset(seed=s)` decides everything about the round: same seed and actions, same pixels. The constructor's
`label` and `teacher` hold for every reset, auto-resets of vector envs included; `options={"label": …,
"teacher": …}` overrides them for one round; `options={"goal": True}` adds `teacher_goal` to a labelled round's
infos (for that round).
"""

from __future__ import annotations

import math
import sys
from typing import Any

import gymnasium as gym
import numpy as np

from protocol.errors import EpisodeOver
from simulator_server.config import ACTIONS, WorldConfig
from simulator_server.tasks import TASKS, Task
from simulator_server.teacher import TEACHER_MODES, Teacher
from simulator_server.world import World


class NavigationEnv(gym.Env[np.ndarray, np.int64]):
    """A first-person navigation task (see the module docstring for the spec)."""

    task_name_default = ""

    metadata = {"render_modes": ["rgb_array", "top"], "render_fps": 30}  # noqa: RUF012 - gymnasium's API

    def __init__(
        self,
        task: str = "reach_flag",
        *,
        render_mode: str | None = None,
        teacher: str = "memory",
        label: bool = False,
        config: WorldConfig | None = None,
        render: bool = True,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; tasks are {sorted(TASKS)}")
        if teacher not in TEACHER_MODES:
            raise ValueError(f"teacher mode {teacher!r} is not one of {TEACHER_MODES}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.config = config or WorldConfig()
        self.task_name = task
        self.teacher_mode = teacher
        self.label_default = bool(label)
        self.task_class = TASKS[task]
        self.render_mode = render_mode
        self.draw_frames = render  # False skips rendering: for teacher-only runs (time limits)
        cam = self.config.camera
        self.observation_space = gym.spaces.Box(0, 255, (cam.height, cam.width, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTIONS))
        self.world = World(self.config)
        self.task: Task | None = None
        self.teacher: Teacher | None = None
        self.frame = np.zeros(self.observation_space.shape, dtype=np.uint8)
        self.over = True

    @property
    def time_limit_default(self) -> int:
        """The task's default time limit in frames."""
        return self.task_class.limit(self.config)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """Start a round; `seed` decides it entirely."""
        super().reset(seed=seed)
        options = dict(options or {})
        mode = options.pop("teacher", self.teacher_mode)
        if mode not in TEACHER_MODES:
            raise ValueError(f"teacher mode {mode!r} is not one of {TEACHER_MODES}")
        self.time_limit = int(options.pop("time_limit", self.time_limit_default))
        if self.time_limit < 1:
            raise ValueError("time_limit must be at least 1 frame")
        self.label = bool(options.pop("label", self.label_default))
        self.goal = bool(options.pop("goal", False))
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; known: teacher, time_limit, label, goal")
        rng = self.np_random
        self.task = self.task_class(self.world)
        self.task.generate(rng)
        self.teacher = Teacher(self.task, mode, np.random.default_rng(rng.integers(2**63)))
        self.frames = 0
        self.collisions = 0
        self.success = False
        self.over = False
        self.frame = self.world.render() if self.draw_frames else self.frame
        return self.frame, self._info([])

    def step(self, action: int | np.integer) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One action; raises `EpisodeOver` after the round ended."""
        if self.task is None or self.over:
            raise EpisodeOver("the round is over (or was never started); call reset()")
        action = int(action)
        if not 0 <= action < len(ACTIONS):
            raise ValueError(f"action {action} is not in 0..{len(ACTIONS) - 1} ({', '.join(ACTIONS)})")
        collided = self.world.act(action)
        self.frames += 1
        reward = 0.0
        events = []
        if collided:
            self.collisions += 1
            reward += self.config.rewards.collision
            events.append("collision")
        outcome = self.task.evaluate()
        reward += outcome.reward
        events += outcome.events
        self.success = outcome.success
        terminated = outcome.terminated
        truncated = not terminated and self.frames >= self.time_limit
        self.over = terminated or truncated
        assert self.teacher is not None
        self.teacher.observe()
        if self.draw_frames:
            self.frame = self.world.render()
        return self.frame, reward, terminated, truncated, self._info(events)

    def teacher_action(self) -> int:
        """The teacher's action for the current state; raises `EpisodeOver` once the round is over."""
        if self.teacher is None or self.over:
            raise EpisodeOver("the round is over (or was never started); call reset()")
        return self.teacher.action()

    def expert_action(self) -> int:
        """`teacher_action()`, or 0 once the round is over: what a policy of an auto-resetting vector env
        answers for a sub-environment whose next step is a reset (that step ignores the action)."""
        return 0 if self.over else self.teacher_action()

    def render(self) -> np.ndarray | None:
        """The frame (`rgb_array`) or the top-down view (`top`)."""
        if self.render_mode == "top":
            return self.world.render_top()
        if self.render_mode == "rgb_array":
            return self.frame
        return None

    def render_top(self, size: int = 256) -> np.ndarray:
        """The top-down view whatever the render mode."""
        if self.task is None:
            raise EpisodeOver("no round; call reset()")
        return self.world.render_top(size)

    def _info(self, events: list[str]) -> dict[str, Any]:
        assert self.task is not None
        x, y = self.world.position
        info: dict[str, Any] = {
            "task": self.task_name,
            "success": self.success,
            "score": self.task.score,
            "collisions": self.collisions,
            "frames": self.frames,
            "pose": {"x": float(x), "y": float(y), "heading_deg": math.degrees(self.world.heading)},
            "events": events,
        }
        if self.over and self.task_class.has_success:
            info["is_success"] = self.success
        if self.label and not self.over:
            assert self.teacher is not None
            action, goal = self.teacher.plan()
            info["teacher_action"] = action
            info["teacher_searching"] = self.teacher.searching
            if self.goal:  # opt-in: it checks every known target's view each frame (BENCHMARKS.md)
                goal_info = self.teacher.goal_info(goal, self.frames)
                if goal_info is not None:
                    info["teacher_goal"] = goal_info
        return info


def register_env(task: type[Task]) -> str:
    """Register `task` with Gymnasium as `ActiveNav/{gym_name}-v{version}` (an env class of its own whose
    docstring is the task's rules, so `help(env.unwrapped)` shows them; `make_vec(...,
    vectorization_mode="vector_entry_point")` gives a `NavigationVectorEnv`); returns the id."""
    env_id = f"ActiveNav/{task.gym_name}-v{task.version}"
    name = f"{task.gym_name}Env"
    module = sys.modules[__name__]
    cls = getattr(module, name, None)
    if cls is None or cls.task_name_default != task.name:
        cls = _env_class(task, name)
        setattr(module, name, cls)  # importable by name, so vector envs in other processes can unpickle it
    if env_id in gym.registry:
        del gym.registry[env_id]

    def make_vector(num_envs: int = 16, **kwargs: Any) -> Any:
        from simulator_server.vector_env import NavigationVectorEnv  # it imports this module

        return NavigationVectorEnv(task.name, num_envs, **kwargs)

    gym.register(id=env_id, entry_point=cls, vector_entry_point=make_vector)
    return env_id


def _env_class(task: type[Task], name: str) -> type[NavigationEnv]:
    class TaskEnv(NavigationEnv):
        task_name_default = task.name

        def __init__(self, **kwargs: Any) -> None:
            """`NavigationEnv(task, **kwargs)`: render_mode, teacher, label, config, render."""
            super().__init__(task.name, **kwargs)

    TaskEnv.__name__ = TaskEnv.__qualname__ = name
    TaskEnv.__doc__ = f"{(task.__doc__ or task.name).strip()}\n\nAs a Gymnasium environment:\n{__doc__}"
    return TaskEnv
