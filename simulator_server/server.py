"""The simulator over TCP: one session (one environment) per connection.

Ops (see PROTOCOL.md): `hello`, `list_tasks`, `reset`, `step`, `teacher`, `render_top`, `close`, and for a
vector of K environments in one session, `reset_many` and `step_many` (one message for all K).
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
from typing import Any

import numpy as np

from protocol import ErrorCode, ProtocolError, Server, Session, encode_image
from protocol.envelope import field
from protocol.errors import bad_argument
from protocol.server import TURN_BUDGET_S
from simulator_server.batch import render_batch
from simulator_server.config import ACTIONS, DEFAULT_MAX_ENVIRONMENTS, WORLD_VERSION, WorldConfig, world_description
from simulator_server.env import EpisodeOver, NavigationEnv
from simulator_server.tasks import TASKS
from simulator_server.teacher import TEACHER_MODES

MAX_SEED = 2**63 - 1


def _libc() -> Any:
    """glibc, for `malloc_trim` (None elsewhere: freed memory is then the allocator's to return)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


_LIBC = _libc()
MAX_VECTOR = 64  # environments in one session's vector (K frames of 32 KB per reply)


class SimSession(Session):
    """A connection's environments, one per task used (so switching tasks costs nothing after the first),
    and its vector: at most 4 + MAX_VECTOR environments."""

    def __init__(self, peer: str, server: SimulatorServer | None = None) -> None:
        super().__init__(peer)
        self.server = server
        self.envs: dict[str, NavigationEnv] = {}
        self.env: NavigationEnv | None = None
        self.vector: list[NavigationEnv] = []  # reset_many / step_many

    @property
    def environments(self) -> int:
        """Environments this session holds."""
        return len(self.envs) + len(self.vector)

    def close(self) -> None:
        """Drop the environments (and have the server hand their memory back to the system soon)."""
        held = self.environments
        self.envs.clear()
        self.env = None
        self.vector = []
        if held and self.server is not None:
            self.server.release_memory_soon()


class SimulatorServer(Server):
    """Serves `NavigationEnv` sessions."""

    kind = "simulator"

    def __init__(self, config: WorldConfig | None = None, max_environments: int = DEFAULT_MAX_ENVIRONMENTS,
                 **kwargs: Any) -> None:  # fmt: skip
        super().__init__(**kwargs)
        self.config = config or WorldConfig()
        self.max_environments = max_environments
        self._trim: asyncio.TimerHandle | None = None
        for op in ("list_tasks", "reset", "step", "teacher", "render_top", "close", "reset_many", "step_many"):
            self.register(op, getattr(self, f"op_{op}"))

    def new_session(self, peer: str) -> SimSession:
        """A session with no environment yet."""
        return SimSession(peer, self)

    def limits(self) -> dict[str, Any]:
        """Adds the frame shape, the world version and the environment limits to the base limits."""
        cam = self.config.camera
        return {**super().limits(), "frame_shape": [cam.height, cam.width, 3], "world_version": WORLD_VERSION,
                "max_vector": MAX_VECTOR, "max_environments": self.max_environments}  # fmt: skip

    def _make_room(self, session: SimSession, more: int) -> None:
        """`overloaded` unless the server can hold `more` environments beyond those alive now."""
        alive = sum(c.session.environments for c in self._connections if isinstance(c.session, SimSession))
        if more > 0 and alive + more > self.max_environments:
            self.counters["error.overloaded"] += 1
            raise ProtocolError(ErrorCode.OVERLOADED, f"this simulator holds {alive} environments and may hold "
                                f"{self.max_environments}; retry later or use another")  # fmt: skip

    def release_memory_soon(self) -> None:
        """Once the closes of the next half second are done: collect cycles and hand freed heap to the system
        (glibc keeps freed memory of many small objects otherwise; 400 environments held 180 MB after they were
        dropped)."""
        if self._trim is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:
            return
        self._trim = loop.call_later(0.5, self._release_memory)

    def _release_memory(self) -> None:
        self._trim = None
        gc.collect()
        if _LIBC is not None:
            _LIBC.malloc_trim(0)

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
        """Start a round: `task`, `seed`, optional `teacher` mode, `label`, `goal`, `time_limit`."""
        task = _task(request)
        seed = _seed(field(request, "seed", int))
        options = _reset_options(request)
        env = session.envs.get(task)
        if env is None:
            self._make_room(session, 1)
            env = session.envs[task] = NavigationEnv(task, config=self.config)
        session.env = env
        frame, info = env.reset(seed=seed, options=options)
        return {"frame": encode_image(frame), "info": _wire_info(info), "time_limit": env.time_limit}

    async def op_reset_many(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """Start rounds in the session's vector: `task`, `seeds` (one per environment), optional `indices`
        (which environments; default all, and the vector becomes `len(seeds)` environments), and the options
        of `reset`. A null seed continues that environment's own generator (Gymnasium's `reset(seed=None)`).
        Replies with the new frames stacked (len(seeds), H, W, 3) and one info each."""
        task = _task(request)
        seeds = [None if s is None else _seed(s) for s in _list(request, "seeds", 1, MAX_VECTOR)]
        options = _reset_options(request)
        indices = request.get("indices")
        if indices is None:
            kept = [env for env in session.vector if env.task_name == task][: len(seeds)]
            self._make_room(session, len(seeds) - len(session.vector))
            # a vector's environments skip their own rendering: the frames of a message are one batch
            session.vector = kept + [NavigationEnv(task, config=self.config, render=False)
                                     for _ in range(len(seeds) - len(kept))]  # fmt: skip
            indices = list(range(len(seeds)))
        else:
            indices = _list(request, "indices", 1, MAX_VECTOR)
            if not all(isinstance(v, int) and not isinstance(v, bool) for v in indices):
                raise bad_argument("indices must be a list of ints")
            if len(indices) != len(seeds):
                raise bad_argument(f"indices has {len(indices)} entries, seeds {len(seeds)}: one seed per index")
            for i in indices:
                if not 0 <= i < len(session.vector):
                    raise bad_argument(f"index {i} is not in the vector of {len(session.vector)} environments")
                if session.vector[i].task_name != task:
                    raise bad_argument(f"environment {i} plays {session.vector[i].task_name}, not {task}")
        # up to 64 worlds to generate: other connections get their turns in between (this one's queue waits)
        vector, infos = session.vector, []
        loop = asyncio.get_running_loop()
        turn_ends = loop.time() + TURN_BUDGET_S
        for i, seed in zip(indices, seeds, strict=True):
            if loop.time() > turn_ends:
                await asyncio.sleep(0)
                turn_ends = loop.time() + TURN_BUDGET_S
            infos.append(_wire_info(vector[i].reset(seed=seed, options=dict(options))[1]))
        frames = _render([vector[i] for i in indices])
        assert frames is not None  # indices has at least one entry
        return {"frames": encode_image(frames), "infos": infos, "time_limit": vector[indices[0]].time_limit}

    def op_step_many(self, session: SimSession, request: dict[str, Any]) -> dict[str, Any]:
        """One action per environment of the vector (by name; null leaves that environment as it is, as
        for one whose round is over). Replies with every environment's frame (K, H, W, 3) and per-environment
        lists: rewards, terminated, truncated, infos (null where no action was given). Nothing is stepped if
        any action is unknown or names an environment whose round is over."""
        vector = session.vector
        if not vector:
            raise ProtocolError(ErrorCode.NOT_READY, "no vector in this session; send 'reset_many' first")
        actions = request.get("actions")
        if not isinstance(actions, list) or len(actions) != len(vector):
            raise bad_argument(f"actions must be a list of {len(vector)} action names or nulls, one per environment")
        ids: list[int | None] = []
        for i, name in enumerate(actions):
            if name is None:
                ids.append(None)
            elif not isinstance(name, str) or name not in ACTIONS:
                raise bad_argument(f"actions[{i}] is {name!r}; actions are {list(ACTIONS)} or null")
            elif vector[i].over:
                raise ProtocolError(ErrorCode.EPISODE_OVER, f"environment {i}'s round is over; reset it first")
            else:
                ids.append(ACTIONS.index(name))
        results = [None if a is None else env.step(a)[1:] for env, a in zip(vector, ids, strict=True)]
        frames = _render([env for env, a in zip(vector, ids, strict=True) if a is not None])
        if frames is None or len(frames) < len(vector):  # some stood still: their frames join the new ones
            frames = np.stack([env.frame for env in vector])
        rewards = [None if r is None else r[0] for r in results]
        terminated = [None if r is None else r[1] for r in results]
        truncated = [None if r is None else r[2] for r in results]
        infos = [None if r is None else _wire_info(r[3]) for r in results]
        return {"frames": encode_image(frames), "rewards": rewards,
                "terminated": terminated, "truncated": truncated, "infos": infos}  # fmt: skip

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


def _render(envs: list[NavigationEnv]) -> np.ndarray | None:
    """Render `envs` as one batch and give each its frame; the frames (len(envs), H, W, 3), None for none."""
    if not envs:
        return None
    frames = render_batch([env.world for env in envs])
    for env, frame in zip(envs, frames, strict=True):
        env.frame = frame
    return frames


def _task(request: dict[str, Any]) -> str:
    task = field(request, "task", str)
    if task not in TASKS:
        raise ProtocolError(ErrorCode.NOT_FOUND, f"unknown task {task!r}; tasks are {sorted(TASKS)}")
    return task


def _seed(seed: object) -> int:
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SEED:
        raise bad_argument(f"seed must be an int in 0..{MAX_SEED}, got {seed!r}")
    return seed


def _list(request: dict[str, Any], name: str, least: int, most: int) -> list[Any]:
    values = field(request, name, list)
    if not least <= len(values) <= most:
        raise bad_argument(f"{name} must have {least}..{most} entries, got {len(values)}")
    return values


def _reset_options(request: dict[str, Any]) -> dict[str, Any]:
    options: dict[str, Any] = {"teacher": field(request, "teacher", str, "memory")}
    if options["teacher"] not in TEACHER_MODES:
        raise bad_argument(f"teacher mode {options['teacher']!r} is not one of {list(TEACHER_MODES)}")
    options["label"] = field(request, "label", bool, False)
    options["goal"] = field(request, "goal", bool, False)
    time_limit = field(request, "time_limit", int, None)
    if time_limit is not None:
        if time_limit < 1:
            raise bad_argument(f"time_limit must be at least 1 frame, got {time_limit}")
        options["time_limit"] = time_limit
    return options


def _env(session: SimSession) -> NavigationEnv:
    if session.env is None:
        raise ProtocolError(ErrorCode.NOT_READY, "no round in this session; send 'reset' first")
    return session.env


def _wire_info(info: dict[str, Any]) -> dict[str, Any]:
    if "teacher_action" in info:
        info = {**info, "teacher_action": ACTIONS[info["teacher_action"]]}
    return info
