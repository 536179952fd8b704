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
