"""What the room holds where a network errs at a wide turn of its teacher (eat_disks, the teacher's own rounds).

    python -m activenav_research.disks.edge_frames MODEL [ROUNDS]

Plays ROUNDS (default 80) of the memory teacher's rounds in-process, from the first test seed (500,000 on:
the test data set's rounds, never trained on), the teacher driving every frame, then runs MODEL (a
recurrent model) over each round's frames from a zero state as training's validation does, the teacher's
actions as the actions performed. For the frames where the teacher turns towards a disk in view at least
`WIDE_DEG` off the heading, by side, it prints how often the model is wrong and, split by right and wrong, how
often another disk is in view (and on which side of the teacher's), and how often the teacher's route bends
(its next waypoint is more than `BEND_DEG` off the straight line to the disk: it steers around something),
how often the disk is at the frame's edge (`EDGE_DEG` off or more) and how often the teacher searched at the
frame before (the disk has just come into its view, or back into it).
It answers whether the model's errors there are a steering rule it lacks or the target choice (which disk:
the teacher takes the one of the shortest route it knows, seen or remembered).
"""

from __future__ import annotations

import math
import sys
from collections import Counter

import numpy as np
import torch

from agent_client.seeds import TEST
from prediction_server.modelfile import load_model
from prediction_server.networks import mean_policy
from prediction_server.preprocess import resolve_precision
from prediction_server.train_recurrent import shard_codes
from simulator_server.config import ACTIONS, TURN_LEFT, TURN_RIGHT
from simulator_server.env import NavigationEnv

WIDE_DEG = 20.0  # a turn to a disk at least this far off (the frame is 60 degrees wide: near its edge)
EDGE_DEG = 27.0  # and at the frame's edge beyond this (its half width is 30 degrees)
BEND_DEG = 3.0  # the teacher's route bends where its next waypoint is more off the disk's line than this


def play(seed: int) -> tuple[np.ndarray, list[int], list[dict[str, object] | None]]:
    """One teacher-driven round: its frames (T, H, W, 3), the teacher's action ids, and at each frame where
    it turns towards a disk in view at least `WIDE_DEG` off, what the room holds there (else None)."""
    env = NavigationEnv("eat_disks", label=True)
    frame, info = env.reset(seed=seed, options={"goal": True})
    frames, actions, notes = [], [], []
    searched = False  # whether the teacher searched at the frame before
    while True:
        note = None
        where = info.get("teacher_goal")  # the teacher's plan for this frame, as the env's info gives it
        if where and where["in_view"] and info["teacher_action"] in (TURN_LEFT, TURN_RIGHT):
            off = math.degrees(float(where["bearing"]))
            if abs(off) >= WIDE_DEG:
                teacher, task, world = env.teacher, env.task, env.world
                assert teacher is not None and task is not None
                goal = teacher.plan()[1]  # its target's position (a pure query), which the info does not hold
                assert goal is not None
                others = [teacher.bearing(t.position) for t in task.targets()
                          if not np.array_equal(t.position, goal)
                          and world.visible(t.position, t.half_width, t.on_floor)]  # fmt: skip
                waypoint = teacher.planner.route(world.position, goal)[0]
                bend = abs(math.degrees(teacher.bearing(waypoint)) - off)
                same = sum(1 for b in others if (b > 0) == (off > 0))
                note = {"side": "L" if off > 0 else "R", "others_same_side": same,
                        "others_other_side": len(others) - same, "bends": bend > BEND_DEG,
                        "edge": abs(off) >= EDGE_DEG, "after_search": searched}  # fmt: skip
        frames.append(frame)
        actions.append(int(info["teacher_action"]))
        notes.append(note)
        searched = bool(info["teacher_searching"])
        frame, _, terminated, truncated, info = env.step(info["teacher_action"])
        if terminated or truncated:
            return np.stack(frames), actions, notes


def main(path: str, rounds: int) -> None:
    """Play, score and print the table (see the module docstring)."""
    module, spec, _ = load_model(path)
    precision = resolve_precision(spec.training["config"].get("precision", "auto"), "cpu")
    to_model = [spec.action_names.index(a) if a in spec.action_names else -100 for a in ACTIONS]  # env id → model's
    counts: Counter[tuple[str, bool, str]] = Counter()
    module.eval()
    for seed in range(TEST.start, TEST.start + rounds):
        frames, actions, notes = play(seed)
        codes = shard_codes(frames, module, spec, precision, torch.device("cpu"))
        performed = torch.tensor([[to_model[a] for a in actions]])
        with torch.inference_mode():
            logits, _, _ = module.member_outputs(torch.from_numpy(codes.astype(np.float32))[None], actions=performed)
        said = mean_policy(logits).argmax(-1)[0].numpy()
        for note, action, answer in zip(notes, actions, said, strict=True):
            if note is None:
                continue
            wrong = int(answer) != to_model[action]
            side = note["side"]
            counts[(side, wrong, "frames")] += 1
            counts[(side, wrong, "another disk in view")] += note["others_same_side"] + note["others_other_side"] > 0
            counts[(side, wrong, "  on the teacher's side")] += note["others_same_side"] > 0
            counts[(side, wrong, "  on the other side")] += note["others_other_side"] > 0
            counts[(side, wrong, "the route bends")] += bool(note["bends"])
            counts[(side, wrong, f"{EDGE_DEG:g}°+ off")] += bool(note["edge"])
            counts[(side, wrong, "the teacher searched the frame before")] += bool(note["after_search"])
            if wrong:
                counts[(side, wrong, f"  the model: {spec.action_names[int(answer)]}")] += 1
    print(f"{rounds} teacher rounds from seed {TEST.start}; {path}; turns to a disk in view {WIDE_DEG:g}°+ off")
    for side in ("L", "R"):
        for wrong in (False, True):
            n = counts[(side, wrong, "frames")]
            rows = sorted(k[2] for k in counts if k[:2] == (side, wrong) and k[2] != "frames")
            shares = ", ".join(f"{row.strip()} {counts[(side, wrong, row)] / max(n, 1):.0%}" for row in rows)
            print(f"  {side} {'wrong' if wrong else 'right'}: {n} frames; {shares}")


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) == 3 else 80)
