"""Demonstration collection: the teacher drives, every frame and the teacher's action are stored.

Episode i of a collection with seed S plays the round with seed S + i. K episodes are played at once in
lock-step, as one vector per simulator address (one `step_many` a tick for all of them), and episodes are
written in index order, whole, until at least the asked number of frames is stored: the same seed gives
the same data set whatever K is, and the same as `play_teacher_round` gives one by one. Resumable:
episodes already on disk are skipped.
"""

from __future__ import annotations

import threading

from tqdm import tqdm

from agent_client.links import SimVecLink
from agent_client.lockstep import Episode, record_rounds, spread
from protocol.dataset import DatasetWriter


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
    slots = spread(agents, len(links))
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
