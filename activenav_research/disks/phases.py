"""Where a network's frames go against its teacher's own, round by round (eat_disks, `evaluate --shadow`).

    python -m activenav_research.disks.phases EVAL.jsonl

EVAL: an `activenav-research evaluate --shadow --out` per-round file where the teacher played its rounds (not
`--teacher-from`): each round has the network's frames by the teacher's phase (`shadow`) and the teacher's own
(`teacher_shadow`). Prints, by the teacher's score of the round (`shadow.by_teacher_score`): the rounds,
each side's disks, and each side's frames a round searching (the teacher knows no disk), heading for a disk
in view and heading for one out of view, with the network minus the teacher a round and a percentile
bootstrap 95 % interval over the rounds (4,000 resamples, seed 0); then each side's frames out of view by
how long the disk had been out of view (`shadow.phase_frames`), a round.
"""

from __future__ import annotations

import sys

import numpy as np

from activenav_research.shadow import by_teacher_score, phase_frames, shadow_of
from agent_client.evaluate import load_records

PHASES = ("searching", "in_view", "unseen")
UNSEEN = ("unseen_1-10", "unseen_11-25", "unseen_26-50", "unseen_51+", "unseen_never")


def interval(diffs: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """The percentile bootstrap 95 % interval of the mean of `diffs` (4,000 resamples)."""
    means = diffs[rng.integers(0, len(diffs), (4000, len(diffs)))].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main(path: str) -> None:
    """Print the comparison described in the module docstring."""
    records = [r for r in load_records(path) if shadow_of(r) and shadow_of(r, "teacher_shadow")]
    if not records:
        raise SystemExit(f"{path} has no round where both the network's and the teacher's frames were counted")
    groups = [(name, [phase_frames(shadow_of(r)) for r in group],
               [phase_frames(shadow_of(r, "teacher_shadow")) for r in group], group)
              for name, group in by_teacher_score(records)]  # fmt: skip
    rng = np.random.default_rng(0)
    print("teacher's disks | rounds | disks net/teacher | frames a round, net / teacher, net - teacher (95 % CI):")
    print("                                              searching | heading in view | heading out of view")
    for name, net, ref, group in groups:
        cells = []
        for phase in PHASES:
            a, b = np.array([f[phase] for f in net], float), np.array([f[phase] for f in ref], float)
            low, high = interval(a - b, rng)
            cells.append(f"{a.mean():5.1f} / {b.mean():5.1f}, {a.mean() - b.mean():+5.1f} ({low:+.1f} to {high:+.1f})")
        disks = f"{sum(r.score for r in group)}/{sum(r.teacher_score or 0 for r in group)}"
        print(f"{name:>15} | {len(group):6d} | {disks:>17} | {' | '.join(cells)}")
    print("frames out of view a round, by frames since the disk showed (net / teacher):")
    for name, net, ref, _ in groups:
        bins = "  ".join(f"{u.removeprefix('unseen_')} {np.mean([f.get(u, 0) for f in net]):.1f} / "
                         f"{np.mean([f.get(u, 0) for f in ref]):.1f}" for u in UNSEEN)  # fmt: skip
        print(f"{name:>15}: {bins}")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    main(sys.argv[1])
