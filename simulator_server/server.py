"""The simulator over TCP: one session (one environment) per connection.

Ops (see PROTOCOL.md): `hello`, `list_tasks`, `reset`, `step`, `teacher`, `render_top`, `close`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from protocol import ErrorCode, ProtocolError, Server, Session, encode_image
from protocol.envelope import field
from protocol.errors import bad_argument
from simulator_server.config import ACTIONS, WORLD_VERSION, WorldConfig, world_description
from simulator_server.env import EpisodeOver, NavigationEnv
from simulator_server.tasks import TASKS
from simulator_server.teacher import TEACHER_MODES

MAX_SEED = 2**63 - 1


class SimSession(Session):
    """A connection's environments, one per task used (so switching tasks costs nothing after the first)."""

    def __init__(self, peer: str) -> None:
        super().__init__(peer)
        self.envs: dict[str, NavigationEnv] = {}
        self.env: NavigationEnv | None = None

    def close(self) -> None:
        """Drop the environments."""
        self.envs.clear()
        self.env = None


class SimulatorServer(Server):
    """Serves `NavigationEnv` sessions."""

    kind = "simulator"

    def __init__(self, config: WorldConfig | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.config = config or WorldConfig()
        for op in ("list_tasks", "reset", "step", "teacher", "render_top", "close"):
            self.register(op, getattr(self, f"op_{op}"))

    def new_session(self, peer: str) -> SimSession:
        """A session with no environment yet."""
        return SimSession(peer)

    def limits(self) -> dict[str, Any]:
        """Adds the frame shape to the base limits."""
        cam = self.config.camera
        return {**super().limits(), "frame_shape": [cam.height, cam.width, 3], "world_version": WORLD_VERSION}

    # --- ops --------------------------------------------------------------------------------------------

    def op_list_tasks(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """Names, time limits, action names, frame shape, teacher modes."""
        cam = self.config.camera
        tasks = [
            {
                "name": name,
                "time_limit": cls.limit(self.config),
                "gym_id": f"ActiveNav/{cls.gym_name}-v{cls.version}",
                "has_success": cls.has_success,
                "description": (cls.__doc__ or "").strip(),
            }
            for name, cls in TASKS.items()
        ]
        return {
            "world": world_description(self.config),
            "tasks": tasks,
            "actions": list(ACTIONS),
            "frame": {"shape": [cam.height, cam.width, 3], "dtype": "uint8"},
            "teacher_modes": list(TEACHER_MODES),
        }

    def op_reset(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """Start a round: `task`, `seed`, optional `teacher` mode, `label`, `time_limit`."""
        task = field(request, "task", str)
        if task not in TASKS:
            raise ProtocolError(ErrorCode.NOT_FOUND, f"unknown task {task!r}; tasks are {sorted(TASKS)}")
        seed = field(request, "seed", int)
        if not 0 <= seed <= MAX_SEED:
            raise bad_argument(f"seed must be in 0..{MAX_SEED}, got {seed}")
        options: dict[str, Any] = {"teacher": field(request, "teacher", str, "memory")}
        if options["teacher"] not in TEACHER_MODES:
            raise bad_argument(f"teacher mode {options['teacher']!r} is not one of {list(TEACHER_MODES)}")
        options["label"] = field(request, "label", bool, False)
        time_limit = field(request, "time_limit", int, None)
        if time_limit is not None:
            if time_limit < 1:
                raise bad_argument(f"time_limit must be at least 1 frame, got {time_limit}")
            options["time_limit"] = time_limit
        env = session.envs.get(task)
        if env is None:
            env = session.envs[task] = NavigationEnv(task, config=self.config)
        session.env = env
        frame, info = env.reset(seed=seed, options=options)
        return {"frame": encode_image(frame), "info": _wire_info(info), "time_limit": env.time_limit}

    def op_step(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """One action by name → frame, reward, terminated, truncated, info."""
        env = _env(session)
        name = field(request, "action", str)
        if name not in ACTIONS:
            raise bad_argument(f"unknown action {name!r}; actions are {list(ACTIONS)}")
        try:
            frame, reward, terminated, truncated, info = env.step(ACTIONS.index(name))
        except EpisodeOver:
            raise ProtocolError(ErrorCode.EPISODE_OVER, "the round is over; send 'reset' to start another") from None
        return {
            "frame": encode_image(frame),
            "reward": reward,
            "terminated": terminated,
            "truncated": truncated,
            "info": _wire_info(info),
        }

    def op_teacher(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """The teacher's action for the current state."""
        env = _env(session)
        if env.over:
            raise ProtocolError(ErrorCode.EPISODE_OVER, "the round is over; send 'reset' to start another")
        return {"action": ACTIONS[env.teacher_action()]}

    def op_render_top(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """The top-down view, `size` pixels on its longer side (default 256, at most 1024)."""
        env = _env(session)
        size = field(request, "size", int, 256)
        if not 32 <= size <= 1024:
            raise bad_argument(f"size must be in 32..1024, got {size}")
        return {"image": encode_image(np.ascontiguousarray(env.render_top(size)))}

    def op_close(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """Drop the session's environments; the connection stays open."""
        session.close()
        return {"closed": True}


def _env(session: SimSession) -> NavigationEnv:
    if session.env is None:
        raise ProtocolError(ErrorCode.NOT_READY, "no round in this session; send 'reset' first")
    return session.env


def _wire_info(info: dict[str, Any]) -> dict[str, Any]:
    if "teacher_action" in info:
        info = {**info, "teacher_action": ACTIONS[info["teacher_action"]]}
    return info
