"""Every round seed the agent wing plays comes from one table: training, test, evaluation, demo and the
active-learning rounds each own a half-open range, and the ranges are disjoint by construction (checked at
import). A round is a pure function of (task, seed), so disjoint ranges mean no evaluation round was ever
seen in training or testing.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass


@dataclass(frozen=True)
class SeedRange:
    """Seeds `start` .. `stop - 1`."""

    name: str
    start: int
    stop: int

    def seed(self, offset: int) -> int:
        """The seed `offset` places into the range; a clear error when it would leave the range."""
        if not 0 <= offset < self.stop - self.start:
            raise ValueError(f"seed offset {offset} is outside the {self.name} range ({self.stop - self.start} seeds)")
        return self.start + offset


TRAIN = SeedRange("train", 0, 500_000)
TEST = SeedRange("test", 500_000, 1_000_000)
EVAL = SeedRange("eval", 1_000_000, 2_000_000)
DEMO = SeedRange("demo", 2_000_000, 3_000_000)
# active learning: run r, iteration i, episode e plays ACTIVE.start + r * 1_000_000 + i * 10_000 + e
ACTIVE = SeedRange("active", 3_000_000, 103_000_000)
ACTIVE_RUN_SEEDS = 100
ACTIVE_EPISODES = 10_000
ACTIVE_ITERATIONS = 100

TABLE = (TRAIN, TEST, EVAL, DEMO, ACTIVE)


def active_seed(run_seed: int, iteration: int, episode: int) -> int:
    """The seed of one active-learning acting round (its own range; a clear error past the table's room)."""
    if not 0 <= run_seed < ACTIVE_RUN_SEEDS:
        raise ValueError(f"active-learning seed {run_seed} must be in 0..{ACTIVE_RUN_SEEDS - 1}")
    if not 0 <= iteration < ACTIVE_ITERATIONS:
        raise ValueError(f"iteration {iteration} must be in 0..{ACTIVE_ITERATIONS - 1}")
    if not 0 <= episode < ACTIVE_EPISODES:
        raise ValueError(f"an iteration plays at most {ACTIVE_EPISODES} rounds")
    return ACTIVE.seed(run_seed * 1_000_000 + iteration * ACTIVE_EPISODES + episode)


def _check_disjoint() -> None:
    ordered = sorted(TABLE, key=lambda r: r.start)
    for a, b in itertools.pairwise(ordered):
        if a.stop > b.start:
            raise AssertionError(f"seed ranges {a.name} and {b.name} overlap")
    if ACTIVE.stop - ACTIVE.start < ACTIVE_RUN_SEEDS * 1_000_000:
        raise AssertionError("the active range cannot hold every run seed")


_check_disjoint()
