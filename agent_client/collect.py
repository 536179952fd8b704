"""Demonstration collection: the teacher drives, every frame and the teacher's action are stored.

Episode i of a collection with seed S plays the round with seed S + i. K episodes are played at once in
lock-step, as one vector per simulator address (one `step_many` a tick for all of them), and episodes are
written in index order, whole, until at least the asked number of frames is stored: the same seed gives
the same data set whatever K is, and the same as `play_teacher_round` gives one by one. Resumable:
episodes already on disk are skipped.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence

from tqdm import tqdm

from agent_client.evaluate import take_some
from agent_client.links import SimVecLink
from agent_client.lockstep import Episode, in_threads, record_rounds, spread
from protocol.dataset import MANIFEST, DatasetWriter, read_manifest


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
    goal: bool = False,
    noise_run: int = 1,
    progress: bool = True,
    players: Sequence[Callable[[list[int]], list[Episode]]] | None = None,
) -> dict:
    """Collect at least `frames` teacher frames of `task` into the data set `out` (with `goal`, each frame's
    teacher target too: the data set's `goal` field; with `noise` > 0, the action performed: its `taken`).
    With `players`, those play the episodes (their indices, `agents` at a time each; elsewhere:
    `ray_backend`) instead of this process's vectors: the data set is the same."""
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
    record_taken = noise > 0  # the actions performed, which are then not the labels
    if record_taken and resume and os.path.exists(os.path.join(out, MANIFEST)):
        record_taken = bool(read_manifest(out).get("taken"))  # a set collected before `taken` goes on without
    writer = DatasetWriter(out, action_names=actions, frame_shape=links[0].frame_shape, resume=resume,
                           world=links[0].world, goals=goal, taken=record_taken)  # fmt: skip
    if noise > 0:  # the labels are then not the actions performed (recorded as `taken`)
        writer.manifest["noise"] = {"probability": noise, "run": noise_run}
    done = writer.episodes
    lock = threading.Lock()
    failed = threading.Event()  # one vector failed: the others take no new episodes
    finished: dict[int, Episode] = {}  # played, waiting for the episodes before them
    progress_bar = tqdm(total=frames, initial=min(writer.samples, frames), desc=f"collect {task}", unit="frame",
                        disable=not progress)  # fmt: skip
    count = {"taken": 0, "next": 0, "written": writer.samples, "episodes": 0, "successes": 0}

    def take() -> int | None:
        with lock:
            if failed.is_set() or count["written"] >= frames:
                return None
            while count["taken"] in done:
                count["taken"] += 1
            count["taken"] += 1
            return count["taken"] - 1

    def finish(episode: Episode) -> None:
        """Write the episodes that are next in index order (until the data set holds `frames`)."""
        with lock:
            finished[episode.index] = episode
            while count["written"] < frames:
                while count["next"] in done:
                    count["next"] += 1
                ready = finished.pop(count["next"], None)
                if ready is None:
                    return
                goals = ready.goals if ready.goals is not None else [None] * len(ready.frames)
                taken = ready.taken if ready.taken is not None and writer.taken else [None] * len(ready.frames)
                rows = zip(ready.frames, ready.actions, goals, taken, strict=True)
                for step, (frame, action, target, performed) in enumerate(rows):
                    writer.add(frame, actions.index(action), task=task, source="demo", seed=ready.seed,
                               episode=ready.index, step=step, goal=target,
                               taken=None if performed is None else actions.index(performed))  # fmt: skip
                writer.maybe_flush()
                count["written"] += len(ready.frames)
                count["episodes"] += 1
                count["successes"] += ready.success
                count["next"] += 1
                progress_bar.update(min(len(ready.frames), max(0, frames - progress_bar.n)))

    def agent(i: int) -> None:
        try:
            record_rounds(
                links[i],
                task,
                take,
                seed,
                finish,
                slots=slots[i],
                teacher=teacher,
                noise=noise,
                keep=keep,
                goal=goal,
                noise_run=noise_run,
            )
        except BaseException:
            failed.set()
            raise

    def remote(i: int) -> None:
        try:
            while indices := take_some(take, agents):
                for episode in players[i](indices):  # type: ignore[index]
                    finish(episode)
        except BaseException:
            failed.set()
            raise

    try:
        in_threads(len(players), remote) if players else in_threads(len(links), agent)
    finally:
        writer.close()
        progress_bar.close()
        for link in links:
            link.close()
    return {"out": out, "samples": writer.samples, "new_episodes": count["episodes"],
            "teacher_successes": count["successes"]}  # fmt: skip
