"""`activenav-research visibility`: in how many of the teacher's frames the task's floor marks show.

The paper argued that active learning fails where the teacher's labels use what the frame does not show;
this counts, for the tasks with floor marks (follow_line's band, eat_disks' disks), the share of the
teacher's frames that show any of them, as the renderer draws them.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

from tqdm import tqdm

from simulator_server.env import NavigationEnv


def marks_in_view(task: str, mode: str, seed: int) -> tuple[int, int]:
    """The teacher plays one round; returns (frames, frames in which the task's floor paint shows).

    A frame shows paint when any of its pixels indexes a paint texture of the round (the band and its
    arrows in follow_line, the disks in eat_disks): the renderer's own answer, not a colour guess.
    """
    env = NavigationEnv(task, teacher=mode, render=False)  # the index image below is the one rendering
    env.reset(seed=seed)
    world = env.world
    frames = shown = 0
    while True:
        ranges = [world.store.entries[("paint", c)][0] for c in world.paint_colours]
        x, y = world.position
        world.prepare()
        index, _ = world.renderer.index_image(float(x), float(y), world.heading, world.sprites)
        frames += 1
        shown += any(((index >= t.offset) & (index < t.offset + world.store.levels * t.size)).any() for t in ranges)
        _, _, terminated, truncated, _ = env.step(env.teacher_action())
        if terminated or truncated:
            return frames, shown


def _marks(args: tuple[str, str, int]) -> tuple[int, int]:
    return marks_in_view(*args)


def measure_visibility(task: str, mode: str, rounds: int, first_seed: int, workers: int) -> dict:
    """The fraction of the teacher's frames (every frame it acts on) in which the task's floor marks show."""
    jobs = [(task, mode, first_seed + i) for i in range(rounds)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(tqdm(pool.map(_marks, jobs, chunksize=8), total=rounds, desc=f"{task}/{mode}", leave=False))
    frames = sum(f for f, _ in results)
    shown = sum(s for _, s in results)
    worst = min(range(rounds), key=lambda i: results[i][1] / results[i][0])
    return {
        "task": task,
        "mode": mode,
        "rounds": rounds,
        "frames": frames,
        "frames_with_marks": shown,
        "fraction": shown / frames,
        "worst_round": {"seed": first_seed + worst, "fraction": results[worst][1] / results[worst][0]},
    }
