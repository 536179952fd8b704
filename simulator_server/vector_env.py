"""`NavigationVectorEnv`: N worlds of one task as one Gymnasium `VectorEnv`, stepped on every core.

`gymnasium.make_vec("simulator_server:ActiveNav/ReachFlag-v1", num_envs=N,
vectorization_mode="vector_entry_point", label=True)` makes one. It returns exactly what the `sync` mode
(N separate environments) returns for the same seeds and actions — observations, rewards, terminations,
truncations and infos (a test compares them) — with the same next-step auto-reset: an environment that ended
is reset by the following `step`, which ignores its action, from its own generator; `label` and `teacher`
hold for every reset, so every observation an agent can act on comes with its `teacher_action`.

**Workers.** A world's step is mostly Python (physics, task rules, the teacher, the renderer's setup around
its compiled kernels), so threads would queue on the GIL. The environments are therefore split into
`workers` contiguous shards: the first stays in this process and the others each live in a worker process,
which renders its frames straight into one shared-memory array. A step sends the actions to the workers,
steps this process's shard meanwhile, then gathers the workers' rewards and infos. `workers=None` (the
default) uses every core once there are enough environments for a worker to pay for its messages
(`auto_workers`); `workers=1` keeps everything in this process. The results are the same either way: each
environment is stepped by the same code from its own generator, wherever it lives.
"""

from __future__ import annotations

import contextlib
import importlib
import itertools
import multiprocessing as mp
import os
import pickle
import time
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from protocol.vector import merge_infos, vector_seeds
from simulator_server.config import WorldConfig
from simulator_server.env import NavigationEnv
from simulator_server.tasks import TASKS

ENVS_PER_WORKER = 2
"""`auto_workers` gives a shard at least this many environments: a vector of 2 on two processes was 0.93x
the same vector in one (its messages cost about what a world's step does), one of 4 was 1.06x."""

_STEP, _CALL = b"s", b"c"  # the first byte of a message to a worker: a step's actions, or a pickled call

REPLY_SPIN_S, COMMAND_SPIN_S = 0.002, 0.0005
"""How long the vector polls for a worker's reply, and a worker for its next command, before sleeping in the
kernel: waking a sleeping process costs tens of microseconds on a virtual machine, as much as a world's
step. A reply is due within a shard's step; a command may be a policy's thinking away, so a worker soon
stops burning a core that the policy may need."""


def _await(conn: Connection, spin_s: float) -> None:
    """Return once `conn` has a message (or is closed), polling for up to `spin_s` first."""
    end = time.perf_counter() + spin_s
    while not conn.poll() and time.perf_counter() < end:
        pass


def auto_workers(num_envs: int, cores: int | None = None) -> int:
    """Shards for `num_envs` environments on `cores` (default: the cores this process may use): one per
    core, but each with at least `ENVS_PER_WORKER` environments, and at least one."""
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, num_envs // ENVS_PER_WORKER))


class _Shard:
    """Environments `lo..hi` of a vector, stepped in the process that holds this object, each rendering its
    frame into its row of `frames` (that shard's slice of the vector's frames)."""

    def __init__(self, envs: list[NavigationEnv], frames: np.ndarray) -> None:
        self.envs = envs
        self.frames = frames
        self.autoreset = np.zeros(len(envs), dtype=bool)

    def reset(self, seeds: list[int | None], options: dict[str, Any] | None) -> list[dict[str, Any]]:
        infos = [env.reset(seed=s, options=options)[1] for env, s in zip(self.envs, seeds, strict=True)]
        self.autoreset[:] = False
        self._render()
        return infos

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        n = len(self.envs)
        rewards = np.zeros(n, dtype=np.float64)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        infos = []
        for i, env in enumerate(self.envs):
            if self.autoreset[i]:
                _, info = env.reset()
            else:
                _, rewards[i], terminated[i], truncated[i], info = env.step(actions[i])
            infos.append(info)
        self.autoreset = terminated | truncated
        self._render()
        return rewards, terminated, truncated, infos

    def call(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> list[Any]:
        results = []
        for env in self.envs:
            attr = getattr(env, name)
            results.append(attr(*args, **kwargs) if callable(attr) else attr)
        return results

    def _render(self) -> None:
        for env, out in zip(self.envs, self.frames, strict=True):
            env.frame = env.world.render(out=out)  # what each environment's own render() and step() then return


def _serve_shard(conn: Connection, memory: str, shape: tuple[int, ...], lo: int, hi: int, make: dict[str, Any]) -> None:
    """A worker process: build environments `lo..hi`, then answer `conn`'s commands until "close" or EOF.
    Every reply is ("ok", value) or ("error", exception)."""
    shm = SharedMemory(memory)
    # (the workers share their parent's resource tracker, which counts the memory once and unlinks it if the
    # parent dies without doing so)
    importlib.import_module(make.pop("task_module"))  # a plug-in task registers itself on import
    frames = np.ndarray(shape, dtype=np.uint8, buffer=shm.buf)
    shard = _Shard([NavigationEnv(render=False, **make) for _ in range(lo, hi)], frames[lo:hi])
    while True:
        try:
            _await(conn, COMMAND_SPIN_S)
            message = conn.recv_bytes()
        except EOFError:
            return
        try:
            if message[:1] == _STEP:  # the hot path: one action byte per environment
                reply: Any = shard.step(np.frombuffer(message, dtype=np.int8, offset=1))
            else:
                command, *args = pickle.loads(message[1:])
                if command == "close":
                    return
                reply = getattr(shard, command)(*args)
            conn.send(("ok", reply))
        except Exception as error:
            try:
                conn.send(("error", error))
            except Exception:  # an exception that does not pickle: its text does
                conn.send(("error", RuntimeError(f"{type(error).__name__}: {error}")))


def _died(k: int, process: mp.process.BaseProcess) -> RuntimeError:
    pid, code = process.pid, process.exitcode
    return RuntimeError(f"vector env worker {k} (pid {pid}) died (exit code {code}); close() this env")


class NavigationVectorEnv(VectorEnv):
    """`num_envs` environments of `task`, stepped together on `workers` processes (see the module docstring)."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, task: str = "reach_flag", num_envs: int = 16, *, teacher: str = "memory",
                 label: bool = False, config: WorldConfig | None = None,
                 render_mode: str | None = None, workers: int | None = None,
                 context: str | None = None) -> None:  # fmt: skip
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        workers = auto_workers(num_envs) if workers is None else workers
        if not 1 <= workers <= num_envs:
            raise ValueError(f"workers must be in 1..num_envs ({num_envs}), got {workers}")
        make = {"task": task, "teacher": teacher, "label": label, "config": config}
        first = NavigationEnv(render=False, **make)  # checks the arguments before any process starts
        self.num_envs = num_envs
        self.workers = workers
        self.render_mode = render_mode
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        bounds = np.linspace(0, num_envs, workers + 1).round().astype(int)
        self._bounds = list(itertools.pairwise(bounds))
        shape = (num_envs, *self.single_observation_space.shape)
        lo, hi = self._bounds[0]
        # this process's frames stay in its own memory (its environments keep views of them); the workers'
        # land in shared memory, at their rows
        self._local = _Shard([first] + [NavigationEnv(render=False, **make) for _ in range(lo + 1, hi)],
                             np.zeros((hi - lo, *shape[1:]), dtype=np.uint8))  # fmt: skip
        self._memory: SharedMemory | None = None
        self._shared: np.ndarray | None = None
        self._remote: list[tuple[mp.process.BaseProcess, Connection]] = []
        if workers > 1:
            self._memory = SharedMemory(create=True, size=int(np.prod(shape)))
            self._shared = np.ndarray(shape, dtype=np.uint8, buffer=self._memory.buf)
            start = mp.get_context(context)
            plugin = {**make, "task_module": TASKS[task].__module__}
            for lo, hi in self._bounds[1:]:
                ours, theirs = start.Pipe()
                args = (theirs, self._memory.name, shape, int(lo), int(hi), plugin)
                process = start.Process(target=_serve_shard, args=args, daemon=True)
                process.start()
                theirs.close()
                self._remote.append((process, ours))

    @property
    def envs(self) -> list[NavigationEnv]:
        """The environments of this process (all of them with `workers=1`)."""
        return self._local.envs

    def _run(self, command: str, *per_shard: list[Any], shared: tuple[Any, ...] = ()) -> list[Any]:
        """Run `command` on every shard (the workers first, then this process's), with each shard's slice of
        every list in `per_shard` and the `shared` arguments; the shards' replies in order. Every worker's
        reply is read before the first shard's error is raised, so the pipes stay in step."""

        def part(values: list[Any], k: int) -> Any:
            lo, hi = self._bounds[k]
            return values[lo:hi]

        for k, (process, conn) in enumerate(self._remote, start=1):
            if command == "step":
                message = _STEP + part(per_shard[0], k).astype(np.int8).tobytes()
            else:
                message = _CALL + pickle.dumps((command, *(part(v, k) for v in per_shard), *shared))
            try:
                conn.send_bytes(message)
            except OSError:
                raise _died(k, process) from None
        replies: list[Any] = []
        errors: list[BaseException] = []
        try:
            replies.append(getattr(self._local, command)(*(part(v, 0) for v in per_shard), *shared))
        except Exception as error:
            errors.append(error)
        for k, (process, conn) in enumerate(self._remote, start=1):
            try:
                _await(conn, REPLY_SPIN_S)
                status, value = conn.recv()
            except (EOFError, OSError):
                raise _died(k, process) from None
            (errors if status == "error" else replies).append(value)
        if errors:
            raise errors[0]
        return replies

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment: `seed` an int (env i gets seed + i), a list of seeds, or None."""
        seeds = vector_seeds(seed, self.num_envs)
        infos = [info for shard in self._run("reset", seeds, shared=(options,)) for info in shard]
        return self._frames(), merge_infos(infos, self.num_envs)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One action per environment; environments that ended on the last step are reset instead."""
        actions = np.asarray(actions).reshape(self.num_envs)
        replies = self._run("step", actions)
        rewards, terminated, truncated = (np.concatenate([r[j] for r in replies]) for j in range(3))
        infos = [info for r in replies for info in r[3]]
        return self._frames(), rewards, terminated, truncated, merge_infos(infos, self.num_envs)

    def _frames(self) -> np.ndarray:
        """A new (N, H, W, 3) array of every environment's current frame."""
        if self._shared is None:
            return self._local.frames.copy()
        return np.concatenate([self._local.frames, self._shared[len(self._local.envs) :]])

    def render(self) -> tuple[np.ndarray, ...] | None:
        """The frames (`rgb_array`), one per environment."""
        return tuple(self._frames()) if self.render_mode == "rgb_array" else None

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call method (or read attribute) `name` of every environment, e.g. `call("teacher_action")`; with
        workers, what it returns must pickle."""
        return tuple(value for shard in self._run("call", shared=(name, args, kwargs)) for value in shard)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute `name` of every environment."""
        return self.call(name)

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the workers and free the shared frames."""
        for process, conn in self._remote:
            with contextlib.suppress(BrokenPipeError, OSError):
                conn.send_bytes(_CALL + pickle.dumps(("close",)))
            conn.close()
            process.join(timeout=5)
            if process.is_alive():
                process.kill()
        self._remote = []
        if self._memory is not None:
            self._shared = None  # no array may point into the memory when it closes
            self._memory.close()
            self._memory.unlink()
            self._memory = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close_extras()
