"""Measure the teachers: success rate and the longest round they need, per task and mode.

As the paper did, a task's time limit is the longest round the teacher needs over many seeded rounds;
`simulator-server time-limits` prints those figures and the limits they suggest.
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

from tqdm import tqdm

from simulator_server.config import WorldConfig, replace_nested
from simulator_server.env import NavigationEnv
from simulator_server.tasks import TASKS


@dataclass
class RoundResult:
    """One teacher round."""

    seed: int
    frames: int
    success: bool
    score: int
    collisions: int


def play_round(task: str, mode: str, seed: int, limit: int) -> RoundResult:
    """The teacher plays one round (no rendering: the teacher needs no pixels)."""
    # Tasks without success (eat_disks) keep their own limit: there is no "longest round" to measure.
    limits = {name: limit for name, cls in TASKS.items() if cls.has_success}
    config = replace_nested(WorldConfig(), task={"time_limits": limits})
    env = NavigationEnv(task, teacher=mode, config=config, render=False)
    env.reset(seed=seed)
    while True:
        _, _, terminated, truncated, info = env.step(env.teacher_action())
        if terminated or truncated:
            return RoundResult(seed, info["frames"], bool(info["success"]), info["score"], info["collisions"])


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


def _play(args: tuple[str, str, int, int]) -> RoundResult:
    return play_round(*args)


def measure(task: str, mode: str, rounds: int, first_seed: int, limit: int, workers: int) -> dict:
    """Play `rounds` seeded rounds and summarise them."""
    jobs = [(task, mode, first_seed + i, limit) for i in range(rounds)]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(
            tqdm(pool.map(_play, jobs, chunksize=8), total=rounds, desc=f"{task}/{mode}", leave=False, unit="round")
        )
    wins = [r for r in results if r.success]
    summary = {
        "task": task,
        "mode": mode,
        "rounds": rounds,
        "success_rate": len(wins) / rounds,
        "longest_success_frames": max((r.frames for r in wins), default=0),
        "mean_frames": sum(r.frames for r in results) / rounds,
        "mean_score": sum(r.score for r in results) / rounds,
        "collisions_per_round": sum(r.collisions for r in results) / rounds,
        "failed_seeds": [r.seed for r in results if not r.success][:20],
    }
    # the suggested limit: the longest round, rounded up to a multiple of 50
    summary["suggested_limit"] = int(math.ceil(summary["longest_success_frames"] / 50.0) * 50)
    return summary
