"""A network's evaluation against flawless copies of its teacher, round by round (eat_disks).

    python -m activenav_research.disks.against_copies EVAL.jsonl[,EVAL2.jsonl ...] COPIES.jsonl [COPIES2.jsonl ...]

EVAL: `agent-client evaluate --out` per-round files (their `teacher_score` is the teacher on the same seed);
COPIES: `activenav-research teacher-ablations --variants search:1,search:2,search:3 --out` per-round files on
the same seeds (`none`, the flawless teacher, must equal the evaluations' teacher round for round). Prints,
in points of the teacher's disks with a percentile bootstrap over the rounds (4,000 resamples, seed 0): the
network's ratio, each copy's, the network minus each copy and minus the copies' mean a round, the rounds
where each ate nothing while the teacher ate some (and the reverse), and the network minus the copies' mean
by the teacher's score of the round (the teacher's luck is independent of both, so the split is fair).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

import numpy as np

from activenav_research.teacher_ablations import AblationRound
from agent_client.compare import by_seed
from agent_client.evaluate import load_records
from agent_client.stats import ratio_interval


def main(evals: list[str], copy_files: list[str]) -> None:
    """Print the comparison described in the module docstring."""
    net = by_seed([r for path in evals for r in load_records(path)], "the evaluations")  # a seed twice: refused
    copies: dict[str, dict[int, int]] = defaultdict(dict)
    for path in copy_files:
        with open(path) as fh:
            for r in (AblationRound(**json.loads(line)) for line in fh if line.strip()):
                copies[r.variant][r.seed] = r.score
    seeds = sorted(net)
    if any(copies[v].get(s) is None for v in copies for s in seeds):
        raise SystemExit("a copy did not play every seed of the evaluations")
    if any(copies["none"][s] != net[s].teacher_score for s in seeds):
        raise SystemExit("the copies' flawless teacher is not the evaluations' teacher on every seed")
    teacher = np.array([net[s].teacher_score for s in seeds], float)
    network = np.array([net[s].score for s in seeds], float)
    names = sorted(v for v in copies if v != "none")
    rows = np.array([[copies[v][s] for s in seeds] for v in names], float)

    def points(x: np.ndarray, sign: str = "+") -> str:
        low, high = (100 * b for b in ratio_interval(x, teacher, resamples=4000))
        return f"{x.sum() / teacher.sum() * 100:{sign}.2f} ({low:{sign}.2f} to {high:{sign}.2f})"

    def zeros(x: np.ndarray) -> str:
        return f"{int(((x == 0) & (teacher > 0)).sum())} / {int(((teacher == 0) & (x > 0)).sum())}"

    print(f"{len(seeds)} rounds; the teacher {int(teacher.sum())} disks")
    print(f"network: {int(network.sum())} disks, {points(network, '')} % of the teacher's; no disk where the teacher "
          f"ate some / the reverse: {zeros(network)}")  # fmt: skip
    for name, row in zip(names, rows, strict=True):
        print(f"{name}: {int(row.sum())} disks, {points(row, '')} %; network - it {points(network - row)} points; "
              f"no disk / the reverse: {zeros(row)}")  # fmt: skip
    mean = rows.mean(0)
    print(f"copies' mean: {mean.sum():.0f} disks, {points(mean, '')} %; network - it {points(network - mean)} points")
    for low, high in ((0, 0), (1, 2), (3, 4), (5, 99)):
        sel = (teacher >= low) & (teacher <= high)
        print(f"rounds the teacher ate {low}-{high}: {int(sel.sum())}, network {int(network[sel].sum())}, copies' "
              f"mean {mean[sel].sum():.1f}, difference {(network - mean)[sel].sum():+.1f} disks")  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    main(sys.argv[1].split(","), sys.argv[2:])
