"""Demonstration collection: the teacher drives, every frame and the teacher's action are stored.

Episode i of a collection with seed S plays the round with seed S + i. K agents play episodes in
parallel (each its own simulator session, spread over the given simulator addresses), and episodes are
written in index order, whole, until at least the asked number of frames is stored: the same seed gives
the same data set whatever K is. Resumable: episodes already on disk are skipped.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from agent_client.links import SimLink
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
    rng = np.random.default_rng([seed, 7919])
    frame, info = sim.reset(task, seed, teacher=teacher, label=True)
    frames, actions = [], []
    while True:
        action = info["teacher_action"]
        if keep >= 1 or rng.random() < keep:
            frames.append(frame.copy())
            actions.append(action)
        if noise > 0 and rng.random() < noise:
            action = NOISE_ACTIONS[int(rng.integers(len(NOISE_ACTIONS)))]
        frame, _, terminated, truncated, info = sim.step(action)
        if terminated or truncated:
            return Episode(index, seed, frames, actions, bool(info["success"]))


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
    links = [SimLink(sims[i % len(sims)], name=f"collector{i}") for i in range(agents)]
    actions = links[0].actions
    writer = DatasetWriter(
        out, action_names=actions, frame_shape=links[0].frame_shape, resume=resume, world=links[0].world
    )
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

    def agent(link: SimLink) -> None:
        try:
            while (i := take()) is not None:
                try:
                    episode = play_teacher_round(link, task, seed + i, teacher, i, noise, keep)
                except ConnectionError:
                    link.reconnect()  # the simulator dropped the session: retry the round once
                    episode = play_teacher_round(link, task, seed + i, teacher, i, noise, keep)
                with lock:
                    finished[i] = episode
                    lock.notify_all()
        except BaseException as exc:
            with lock:
                failures.append(exc)
                stop.set()
                lock.notify_all()

    threads = [threading.Thread(target=agent, args=(link,), daemon=True) for link in links]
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
