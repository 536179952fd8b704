"""Which way a network turns, against its teacher, by the side its teacher's target is on (eat_disks).

    python -m activenav_research.disks.sides MODEL [ROUNDS]

Plays the first ROUNDS (default 40) of table3's rounds (seeds 1,000,000 on) with MODEL, one at a time on a
local stack, the memory teacher labelling each frame (never acting; `evaluate --shadow` counts the same frames
but not by side), and prints: for the frames where the teacher heads for a disk, by the side the disk is on
(its bearing: left or right of the heading), whether the frame shows it (in view, or out of view for 1-10,
11-50, 51+ frames) and, in view, how far off the heading it is, each "teacher>network" pair of actions as a
share of those frames; then both sides' actions while the teacher searches.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from typing import Any

import numpy as np

from agent_client.launcher import Stack
from agent_client.links import PredictorLink, SimLink
from agent_client.lockstep import play_policy_round
from agent_client.seeds import EVAL

OFF_EDGES_DEG = (3, 10, 20)  # `off_band`'s limits (degrees off the heading; the teacher turns from the first)


def off_band(bearing: float) -> str:
    """How far off the heading a target in view is (its bearing in radians): "<3°", "3-10°", "10-20°", "20°+"
    (`OFF_EDGES_DEG`; a band holds its lower limit)."""
    off, low = abs(math.degrees(bearing)), 0
    for edge in OFF_EDGES_DEG:
        if off < edge:
            return f"<{edge}°" if low == 0 else f"{low}-{edge}°"
        low = edge
    return f"{low}°+"


def unseen_band(unseen: float) -> str:
    """How long a target has been out of view (frames, > 0): "1-10", "11-50" or "51+"."""
    return "1-10" if unseen <= 10 else "11-50" if unseen <= 50 else "51+"


def where(goal: dict[str, Any]) -> tuple[str, str]:
    """The side of a target (`teacher_goal`) and its view: "in view, 3-10°", "out of view 11-50", …."""
    side = "left" if goal["bearing"] > 0 else "right"
    if goal["in_view"]:
        return side, "in view, " + off_band(goal["bearing"])
    return side, "out of view " + unseen_band(goal["unseen_frames"])


def main(model: str, rounds: int) -> None:
    """Print the tables described in the module docstring."""
    pairs: Counter[tuple[str, str, str]] = Counter()
    searching: Counter[tuple[str, str]] = Counter()
    with Stack(model) as stack:
        sim, pred = SimLink(stack.simulator), PredictorLink(stack.predictor)

        def count(frame: np.ndarray, info: dict[str, Any], prediction: dict[str, Any] | None) -> None:
            if prediction is None:
                return
            teacher, net = info["teacher_action"], prediction["action"]
            if info["teacher_searching"]:
                searching[("teacher", teacher)] += 1
                searching[("network", net)] += 1
            elif info.get("teacher_goal") is not None:
                pairs[(*where(info["teacher_goal"]), f"{teacher}>{net}")] += 1

        for seed in range(EVAL.start, EVAL.start + rounds):
            play_policy_round(sim, pred, "eat_disks", seed, sim.time_limit("eat_disks"), on_frame=count, label=True,
                              goal=True)  # fmt: skip
        sim.close()
        pred.close()
    print(f"{rounds} rounds; heading for a disk: share of the frames of each side and view, teacher>network")
    groups = sorted({key[:2] for key in pairs})
    for side, view in groups:
        total = sum(v for k, v in pairs.items() if k[:2] == (side, view))
        kinds = sorted(((k[2], v) for k, v in pairs.items() if k[:2] == (side, view)), key=lambda kv: -kv[1])
        print(f"  {side:>5}, {view:<18} {total / rounds:5.1f} a round: "
              + ", ".join(f"{kind} {v / total * 100:.0f} %" for kind, v in kinds[:4]))  # fmt: skip
    for who in ("teacher", "network"):
        total = sum(v for k, v in searching.items() if k[0] == who)
        shares = ", ".join(f"{a} {v / total * 100:.0f} %" for (w, a), v in searching.most_common() if w == who)
        print(f"  while the teacher searches, the {who}: {shares}")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        raise SystemExit(__doc__)
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) == 3 else 40)
