"""Annotated rollouts: what the network sees, what it does, how unsure it is, and what the teacher would do.

`watch_rounds` plays rounds with the network driving (the teacher labels every frame, as in active learning,
but never acts) and returns one annotated picture per frame; `write_watch` writes them as a WebM video (VP8:
plays in browsers) and an MP4. Each picture, left to right:

- the network's first-person input frame (scaled ×8/3 with nearest neighbours: its pixels, not a smoothed one),
- the top-down view with the trajectory so far,
- a panel: the seed and frame number, the network's probability for each action as a bar (its choice
  highlighted, the teacher's action marked ◂T), the output entropy against β (a red bar beyond the β line: the
  teacher would be asked there), the teacher's action and whether the network agrees, and at the end of the
  round a banner: success, or failure and why (time limit, collision, wrong object).

`label_panel` captions a trajectory sheet's panel (seed, outcome, frames, collisions; failures framed red).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent_client.links import PredictorLink, SimLink
from agent_client.lockstep import play_policy_round
from agent_client.policy import ARGMAX, Policy

HEIGHT = 240  # every column of a picture is this tall
FIRST_PERSON_WIDTH = 320  # the 120×90 frame at ×8/3
TOP_SIZE = 240
PANEL_WIDTH = 292
GAP = 6
WIDTH = FIRST_PERSON_WIDTH + GAP + TOP_SIZE + GAP + PANEL_WIDTH  # 864: even, as video codecs want
HOLD_FRAMES = 20  # the last picture of a round is held this long (1 s at 20 fps) with its outcome

Color = tuple[int, int, int]
BACKGROUND = (20, 20, 20)
TEXT = (230, 230, 230)
DIM = (150, 150, 150)
GREEN = (60, 200, 90)
RED = (230, 60, 60)
YELLOW = (240, 200, 40)
BAR = (90, 110, 140)
SHORT = {"turn_left": "left", "turn_right": "right", "forward": "forward", "backward": "back"}


@dataclass
class Step:
    """What the panel shows for one frame."""

    seed: int
    frame: int
    time_limit: int
    probs: dict[str, float]
    entropy: float
    beta: float
    action: str
    teacher_action: str | None
    outcome: str | None = None  # set on a round's last picture: "success", "failure: ...", "score N"
    success: bool | None = None


@dataclass
class Watched:
    """One watched round: its final info and its annotated pictures (the last one held `HOLD_FRAMES` times)."""

    seed: int
    info: dict[str, Any]
    pictures: list[np.ndarray] = field(default_factory=list)
    outcome: str = ""  # the end banner: SUCCESS, FAILURE: why, or the score
    success: bool | None = None  # None for eat_disks
    agreement: float = 0.0  # fraction of frames on which the network's action was the teacher's
    above_beta: float = 0.0  # fraction of frames whose entropy exceeded beta


def _text(image: np.ndarray, text: str, x: int, y: int, color: Color = TEXT, scale: float = 0.45,
          thickness: int = 1) -> None:  # fmt: skip
    import cv2

    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)


def _rect(image: np.ndarray, x0: int, y0: int, x1: int, y1: int, color: Color, fill: bool = True) -> None:
    import cv2

    cv2.rectangle(image, (x0, y0), (x1, y1), color, -1 if fill else 1)


def outcome_of(task: str, info: dict[str, Any], truncated: bool) -> tuple[str, bool | None]:
    """The banner of a finished round and whether it succeeded (None for eat_disks, which has a score)."""
    if task == "eat_disks":
        return f"ate {info.get('score', 0)} disks", None
    if info.get("success"):
        return "SUCCESS", True
    events = [e for e in info.get("events", []) if e != "collision"]  # e.g. reached_ball, left_line
    if events:
        return f"FAILURE: {events[-1].replace('_', ' ')}", False
    return ("FAILURE: time limit" if truncated else "FAILURE"), False


def panel(step: Step) -> np.ndarray:
    """The annotation panel (HEIGHT × PANEL_WIDTH RGB) for one frame."""
    image = np.full((HEIGHT, PANEL_WIDTH, 3), BACKGROUND, dtype=np.uint8)
    _text(image, f"seed {step.seed}", 8, 18, DIM)
    _text(image, f"frame {step.frame}/{step.time_limit}", 150, 18, DIM)
    x0, x1 = 78, PANEL_WIDTH - 62
    y = 40
    for name, p in step.probs.items():
        chosen = name == step.action
        _text(image, SHORT.get(name, name), 8, y + 12, TEXT if chosen else DIM)
        _rect(image, x0, y, x1, y + 16, (45, 45, 45))
        _rect(image, x0, y, x0 + int(round((x1 - x0) * p)), y + 16, YELLOW if chosen else BAR)
        _text(image, f"{p:.2f}", x1 + 4, y + 12, TEXT if chosen else DIM, 0.4)
        if name == step.teacher_action:
            _text(image, "<T", x1 + 40, y + 12, GREEN, 0.45)
        y += 24
    # entropy against beta, on the scale 0 .. ln(number of actions)
    top = max(math.log(max(len(step.probs), 2)), 1e-9)
    y += 8
    _text(image, "entropy", 8, y + 12, TEXT)
    _rect(image, x0, y, x1, y + 16, (45, 45, 45))
    asks = step.entropy > step.beta
    _rect(image, x0, y, x0 + int(round((x1 - x0) * min(step.entropy / top, 1.0))), y + 16, RED if asks else GREEN)
    bx = x0 + int(round((x1 - x0) * min(step.beta / top, 1.0)))
    _rect(image, bx - 1, y - 4, bx + 1, y + 20, TEXT)
    _text(image, f"{step.entropy:.2f}", x1 + 4, y + 12, TEXT, 0.4)
    y += 36
    _text(image, f"beta {step.beta:.2f}: " + ("would ask the teacher" if asks else "sure enough"), 8, y,
          RED if asks else DIM, 0.42)  # fmt: skip
    y += 24
    if step.teacher_action is not None:
        agree = step.teacher_action == step.action
        _text(image, f"teacher: {SHORT.get(step.teacher_action, step.teacher_action)}", 8, y)
        _text(image, "agrees" if agree else "disagrees", 170, y, GREEN if agree else RED)
    if step.outcome is not None:
        color = DIM if step.success is None else (GREEN if step.success else RED)
        _rect(image, 0, HEIGHT - 44, PANEL_WIDTH - 1, HEIGHT - 1, color)
        _text(image, step.outcome, 10, HEIGHT - 15, (0, 0, 0), 0.62, 2)
    return image


def compose(first_person: np.ndarray, top: np.ndarray, step: Step) -> np.ndarray:
    """One annotated picture (HEIGHT × WIDTH RGB): first person, top view, panel."""
    import cv2

    out = np.full((HEIGHT, WIDTH, 3), BACKGROUND, dtype=np.uint8)
    fp = cv2.resize(first_person, (FIRST_PERSON_WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST)
    out[:, :FIRST_PERSON_WIDTH] = fp
    x = FIRST_PERSON_WIDTH + GAP
    out[:, x : x + TOP_SIZE] = cv2.resize(top, (TOP_SIZE, TOP_SIZE), interpolation=cv2.INTER_AREA)
    x += TOP_SIZE + GAP
    out[:, x : x + PANEL_WIDTH] = panel(step)
    return out


def watch_round(sim: SimLink, predictor: PredictorLink, task: str, seed: int, beta: float,
                time_limit: int | None = None, policy: Policy = ARGMAX) -> Watched:  # fmt: skip
    """The network plays the round of `seed` by `policy` (as in evaluation: the same round; `time_limit`
    default: the task's) while the teacher labels each frame."""
    limit = time_limit or sim.time_limit(task)
    watched = Watched(seed, {})
    counts = {"agree": 0, "above": 0}
    last: list[Step] = []

    def picture(frame: np.ndarray, info: dict[str, Any], prediction: dict[str, Any] | None) -> None:
        if prediction is None:  # the end: the last step's panel with the outcome, held
            step = last[0]
            # a failure without a failure event ran out of time (a terminating failure always names itself)
            step.outcome, step.success = outcome_of(task, info, info["frames"] >= limit)
            step.frame = int(info.get("frames", step.frame))
            watched.pictures += [compose(frame, sim.render_top(TOP_SIZE), step)] * HOLD_FRAMES
            return
        step = Step(seed, int(info.get("frames", 0)), limit, prediction["probs"], float(prediction["entropy"]), beta,
                    prediction["action"], info.get("teacher_action"))  # fmt: skip
        counts["agree"] += step.teacher_action == step.action
        counts["above"] += step.entropy > beta
        last[:] = [step]
        watched.pictures.append(compose(frame, sim.render_top(TOP_SIZE), step))

    watched.info = play_policy_round(sim, predictor, task, seed, limit, on_frame=picture, label=True, policy=policy)
    n = len(watched.pictures) - HOLD_FRAMES
    watched.agreement, watched.above_beta = counts["agree"] / n, counts["above"] / n
    watched.outcome, watched.success = last[0].outcome or "", last[0].success
    return watched


def watch_rounds(sim: str, predictor: str, task: str, seeds: Iterable[int], beta: float,
                 time_limit: int | None = None, policy: Policy = ARGMAX) -> list[Watched]:  # fmt: skip
    """`watch_round` for each seed on one simulator session and one predictor connection."""
    link, pred = SimLink(sim, name="watch"), PredictorLink(predictor, name="watch")
    try:
        return [watch_round(link, pred, task, seed, beta, time_limit, policy) for seed in seeds]
    finally:
        link.close()
        pred.close()


def pick_seeds(records: Iterable[Any], count: int) -> list[int]:
    """Seeds worth watching from evaluation records (with `.seed` and `.success`): the first failure when there
    is one, the rest the first rounds, in seed order."""
    records = sorted(records, key=lambda r: r.seed)
    failures = [r.seed for r in records if not r.success]
    chosen = failures[:1]
    for r in records:
        if len(chosen) >= count:
            break
        if r.seed not in chosen:
            chosen.append(r.seed)
    return sorted(chosen)


def write_watch(base: str, rounds: list[Watched], fps: int = 20) -> list[str]:
    """Write the rounds' pictures, one after the other, as BASE.webm (VP8) and BASE.mp4; the paths."""
    from agent_client.plots import write_video

    pictures = [p for r in rounds for p in r.pictures]
    paths = [base + ".webm", base + ".mp4"]
    for path in paths:
        write_video(path, pictures, fps=fps)
    return paths


def label_panel(image: np.ndarray, seed: int, success: bool | None, frames: int, collisions: int,
                score: int | None = None) -> np.ndarray:  # fmt: skip
    """A trajectory-sheet panel with its caption below (seed, outcome, frames, collisions); a failure is framed
    red and its caption says FAILED."""
    h, w = image.shape[:2]
    out = np.full((h + 38, w, 3), BACKGROUND, dtype=np.uint8)
    out[:h] = image
    if success is None:
        outcome, color = f"{score} disks", TEXT
    else:
        outcome, color = ("success", GREEN) if success else ("FAILED", RED)
    _text(out, f"seed {seed}  {outcome}", 4, h + 15, color, 0.42)
    _text(out, f"{frames} frames, {collisions} collisions", 4, h + 32, DIM, 0.4)
    if success is False:
        for t in range(3):
            _rect(out, t, t, w - 1 - t, h + 37 - t, RED, fill=False)
    return out
