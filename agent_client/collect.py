"""Demonstration collection: the teacher drives, every frame and the teacher's action are stored.

Episode i of a collection with seed S plays the round with seed S + i. K episodes are played at once in
lock-step, as one vector per simulator address (one `step_many` a tick for all of them), and episodes are
written in index order, whole, until at least the asked number of frames is stored: the same seed gives
the same data set whatever K is, and the same as `play_teacher_round` gives one by one. Resumable:
episodes already on disk are skipped.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from agent_client.links import SimLink, SimVecLink
from agent_client.lockstep import step_or_reconnect
from protocol.dataset import DatasetWriter


@dataclass
class Episode:
    """One teacher round, as recorded."""

    index: int
    seed: int
    frames: list[np.ndarray]
    actions: list[str]
    success: bool


NOISE_ACTIONS = ("turn_left", "turn_right", "forward")


def play_teacher_round(
    sim: SimLink, task: str, seed: int, teacher: str, index: int, noise: float = 0.0, keep: float = 1.0
) -> Episode:
    """Play one round with the teacher's actions (which come with each step, no extra round trip).

    With `noise` > 0, each step performs a random action with that probability instead of the teacher's
    (the recorded label is still the teacher's): the data then covers states just off the teacher's
    path, where a learned policy ends up when it errs (the DART remedy for covariate shift).
    With `keep` < 1 each frame is stored with that probability: the same number of frames then comes
    from more rounds (more rooms, palettes and lighting) and neighbouring frames are less alike.
    """
    frame, info = sim.reset(task, seed, teacher=teacher, label=True)
    recorder = _Recorder(index, seed, noise, keep)
    while True:
        action = recorder.act(frame, info["teacher_action"])
        frame, _, terminated, truncated, info = sim.step(action)
        if terminated or truncated:
            return recorder.episode(bool(info["success"]))


class _Recorder:
    """One episode being recorded: which frames it keeps and which actions it performs (noise), drawn from
    its own generator seeded by the round's seed, so it records the same whoever plays it."""

    def __init__(self, index: int, seed: int, noise: float, keep: float) -> None:
        self.index, self.seed, self.noise, self.keep = index, seed, noise, keep
        self.rng = np.random.default_rng([seed, 7919])
        self.frames: list[np.ndarray] = []
        self.actions: list[str] = []

    def act(self, frame: np.ndarray, label: str) -> str:
        """Record (frame, label) if kept; the action to perform."""
        if self.keep >= 1 or self.rng.random() < self.keep:
            self.frames.append(frame.copy())
            self.actions.append(label)
        if self.noise > 0 and self.rng.random() < self.noise:
            return NOISE_ACTIONS[int(self.rng.integers(len(NOISE_ACTIONS)))]
        return label

    def episode(self, success: bool) -> Episode:
        """The finished episode."""
        return Episode(self.index, self.seed, self.frames, self.actions, success)


def record_rounds(
    sim: SimVecLink,
    task: str,
    take: Callable[[], int | None],
    seed: int,
    done: Callable[[Episode], None],
    *,
    slots: int,
    teacher: str = "memory",
    noise: float = 0.0,
    keep: float = 1.0,
) -> None:
    """Record teacher episodes `take()` (None: no more) in `slots` lock-step rounds; `done(episode)` for each."""
    active: dict[int, _Recorder] = {}
    for i in range(slots):
        index = take()
        if index is None:
            break
        active[i] = _Recorder(index, seed + index, noise, keep)
    if not active:
        return
    n = len(active)

    def start_all() -> tuple[np.ndarray, list[str]]:
        # a retired slot's environment is a placeholder that is never stepped
        seeds = [active[i].seed if i in active else 0 for i in range(n)]
        frames, infos = sim.reset_many(task, seeds, teacher=teacher, label=True)
        return frames, [info["teacher_action"] for info in infos]

    frames, labels = start_all()
    retried = False
    while active:
        actions: list[str | None] = [None] * n
        for i, recorder in active.items():
            actions[i] = recorder.act(frames[i], labels[i])
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # the episodes in flight start over (the same data)
            for i, recorder in active.items():
                active[i] = _Recorder(recorder.index, recorder.seed, noise, keep)
            frames, labels = start_all()
            continue
        frames, _, terminated, truncated, infos = result
        restart: list[int] = []
        for i in list(active):
            info = infos[i]
            assert info is not None
            if not (terminated[i] or truncated[i]):
                labels[i] = info["teacher_action"]
                continue
            done(active[i].episode(bool(info["success"])))
            index = take()
            if index is None:
                del active[i]
            else:
                active[i] = _Recorder(index, seed + index, noise, keep)
                restart.append(i)
        if restart:
            new, new_infos = sim.reset_many(task, [active[i].seed for i in restart], indices=restart,
                                            teacher=teacher, label=True)  # fmt: skip
            frames = frames.copy()
            for j, i in enumerate(restart):
                frames[i] = new[j]
                labels[i] = new_infos[j]["teacher_action"]


def collect(
    sims: list[str],
    *,
    task: str,
    frames: int,
    seed: int,
    out: str,
    teacher: str = "memory",
    agents: int = 1,
    resume: bool = False,
    noise: float = 0.0,
    keep: float = 1.0,
    progress: bool = True,
) -> dict:
    """Collect at least `frames` teacher frames of `task` into the data set `out`."""
    # two vectors per simulator: a server started with --workers 2 then gets a connection per worker (the
    # kernel spreads connections), and one vector steps while the other's reply is on its way
    addresses = [sims[i % len(sims)] for i in range(min(agents, 2 * len(sims)))]
    links = [SimVecLink(address, name=f"collector{i}") for i, address in enumerate(addresses)]
    slots = [agents // len(links) + (i < agents % len(links)) for i in range(len(links))]
    actions = links[0].actions
    try:
        links[0].time_limit(task)  # an unknown task is a clear error before anything is written
    except ValueError:
        for link in links:
            link.close()
        raise
    writer = DatasetWriter(out, action_names=actions, frame_shape=links[0].frame_shape, resume=resume,
                           world=links[0].world)  # fmt: skip
    done = writer.episodes
    finished: dict[int, Episode] = {}
    failures: list[BaseException] = []
    lock = threading.Condition()
    next_index = [0]
    stop = threading.Event()

    def take() -> int | None:
        with lock:
            while next_index[0] in done:
                next_index[0] += 1
            if stop.is_set():
                return None
            i = next_index[0]
            next_index[0] += 1
            return i

    def finish(episode: Episode) -> None:
        with lock:
            finished[episode.index] = episode
            lock.notify_all()

    def agent(i: int) -> None:
        try:
            record_rounds(links[i], task, take, seed, finish, slots=slots[i], teacher=teacher, noise=noise, keep=keep)
        except BaseException as exc:
            with lock:
                failures.append(exc)
                stop.set()
                lock.notify_all()

    threads = [threading.Thread(target=agent, args=(i,), daemon=True) for i in range(len(links))]
    for t in threads:
        t.start()
    bar = tqdm(total=frames, initial=min(writer.samples, frames), desc=f"collect {task}", unit="frame",
               disable=not progress)  # fmt: skip
    written, index, successes, episodes = writer.samples, 0, 0, 0
    try:
        while written < frames:
            with lock:
                while index in done:
                    index += 1
                while index not in finished and not failures:
                    lock.wait(timeout=1.0)
                if failures:
                    raise failures[0]
                episode = finished.pop(index)
            for step, (frame, action) in enumerate(zip(episode.frames, episode.actions, strict=True)):
                writer.add(frame, actions.index(action), task=task, source="demo", seed=episode.seed,
                           episode=episode.index, step=step)  # fmt: skip
            writer.maybe_flush()
            written += len(episode.frames)
            successes += episode.success
            episodes += 1
            bar.update(min(len(episode.frames), max(0, frames - bar.n)))
            index += 1
    finally:
        stop.set()
        writer.close()
        bar.close()
        for t in threads:
            t.join(timeout=30)
        for link in links:
            link.close()
    return {"out": out, "samples": writer.samples, "new_episodes": episodes, "teacher_successes": successes}
