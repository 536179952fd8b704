"""The shadow: the teacher labels the network's own frames while it plays (and may act in chosen phases of its
own), and where each side's frames go; the research wing's analysis evaluation (`activenav-research evaluate
--shadow / --teacher-acts / --teacher-from`), built on the product's `evaluate` and its `lockstep.Watcher`.

The counts of a round (`Shadow`): `frames`, `agree` (the network took the teacher's action), the same two over
the frames where the teacher was `searching` (`search_frames`, `search_agree`), each kind of disagreement
(`heading:forward>turn_left`: the teacher, heading for a target, would have gone forward where the network
turned left; `searching:...`), and the frames where the teacher heads for a target by its distance and view
(`goal_key`: `goal:6-8:in_view`, 6 to 8 m away and in the frame; `goal:6-8:unseen_1-10`, out of view for 1
to 10 frames; with `:agree` those where the network agreed). The teacher's own round is counted the same way
(`teacher_shadow`: its every frame agrees; it is its time by phase that tells), and `scored_at` lists the
frame at which each point of a round's score came (a disk eaten).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
import tempfile
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from agent_client.evaluate import RoundRecord, evaluate, load_records, summarise
from agent_client.lockstep import Watcher
from protocol.atomicfile import atomic_write

SHADOW_COUNTS = ("frames", "agree", "search_frames", "search_agree")
GOAL_BINS_M = (2.0, 4.0, 6.0, 8.0)  # `shadow`'s distance bins of the teacher's target: 0-2, 2-4, 4-6, 6-8, 8+ m
UNSEEN_BINS = (11, 26, 51)  # and of the frames it has been out of view: 1-10, 11-25, 26-50, 51+
# the teacher's phases of a frame (`SlotView.phases`), where `Shadow(teacher_acts=)` lets the teacher act;
# `in_view` is `in_view_turn` (the teacher's label turns) and `in_view_forward` (it goes forward) together, and
# `in_view_turn` is `in_view_turn_small` (its target under `SMALL_TURN_DEG` off the heading) and `_wide`;
# `in_view_turn_onset` is a turn's first frame (the teacher's label at the frame before was not this turn)
TEACHER_PHASES = ("searching", "in_view", "in_view_turn", "in_view_forward", "in_view_turn_small",
                  "in_view_turn_wide", "in_view_turn_onset", "unseen_1-10", "unseen_11-25", "unseen_26-50",
                  "unseen_51+", "unseen_never")  # fmt: skip
SMALL_TURN_DEG = 10.0  # a turn to a target less off than this is `in_view_turn_small` (the teacher turns from 3°)


def _bin(value: float, edges: tuple[float, ...], low: float, last: float = 0) -> str:
    """The bin of `value` between `edges`, from `low`: "0-2" (0 ≤ value < 2), …, "8+"; a bin's name ends
    at `edge - last` (1 for counts: "1-10" is 1 ≤ value < 11)."""
    for edge in edges:
        if value < edge:
            return f"{low:g}-{edge - last:g}"
        low = edge
    return f"{low:g}+"


def goal_key(goal: dict[str, Any]) -> str:
    """The `shadow` count of a teacher's target (`teacher_goal`): "goal:6-8:in_view", or with the frames
    since it showed "goal:2-4:unseen_11-25" ("unseen_never": it never showed in this round)."""
    return f"goal:{_bin(goal['distance'], GOAL_BINS_M, 0.0)}:{goal_view(goal)}"


def goal_view(goal: dict[str, Any]) -> str:
    """Whether a teacher's target (`teacher_goal`) shows in the frame, or for how many frames it has not:
    "in_view", "unseen_1-10", …, "unseen_never" (it never showed in this round)."""
    if goal["in_view"]:
        return "in_view"
    unseen = goal.get("unseen_frames")
    return "unseen_never" if unseen is None else f"unseen_{_bin(unseen, UNSEEN_BINS, 1, last=1)}"


@dataclass
class SlotView:
    """What the shadow knows of one slot's round: the teacher's label and target of the current frame, the
    label of the frame before, and the round's counts so far."""

    label: str | None = None
    previous_label: str | None = None
    searching: bool = False
    goal: dict[str, Any] | None = None
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SHADOW_COUNTS, 0))
    scored_at: list[int] = field(default_factory=list)

    def read(self, info: dict[str, Any], first: bool = False) -> None:
        """Take the teacher's label and target for the current frame from its info; the label it replaces
        becomes `previous_label` (None at a round's `first` frame)."""
        self.previous_label = None if first else self.label
        self.label, self.searching = info.get("teacher_action"), bool(info.get("teacher_searching"))
        self.goal = info.get("teacher_goal")

    def phases(self) -> tuple[str, ...]:
        """The `TEACHER_PHASES` of the current frame: `searching`, or heading for a target `in_view` or out of
        view (`unseen_1-10`, …, `unseen_never`: `goal_view`), in view also whether the teacher's label turns
        (`in_view_turn`) or goes forward (`in_view_forward`), a turn's angle to the target (`in_view_turn_small`:
        under `SMALL_TURN_DEG`; `in_view_turn_wide`) and whether it starts there (`in_view_turn_onset`: the label
        at the frame before was not this turn); none without a label."""
        if self.searching:
            return ("searching",)
        phase = None if self.goal is None else goal_view(self.goal)
        if phase != "in_view":
            return () if phase is None else (phase,)
        if self.label == "forward":
            return phase, "in_view_forward"
        assert self.goal is not None
        small = abs(math.degrees(self.goal["bearing"])) < SMALL_TURN_DEG
        onset = ("in_view_turn_onset",) if self.previous_label != self.label else ()
        return phase, "in_view_turn", "in_view_turn_small" if small else "in_view_turn_wide", *onset

    def tally(self, action: str) -> None:
        """Count `action` against the teacher's label for the same frame."""
        agree = int(action == self.label)
        self.counts["frames"] += 1
        self.counts["agree"] += agree
        if self.searching:
            self.counts["search_frames"] += 1
            self.counts["search_agree"] += agree
        elif self.goal is not None:  # heading: by how far the target is and how long since the frame showed it
            key = goal_key(self.goal)
            self.counts[key] = self.counts.get(key, 0) + 1
            self.counts[key + ":agree"] = self.counts.get(key + ":agree", 0) + agree
        if not agree:  # which disagreement: "heading:forward>turn_left" is the teacher's forward, the network's left
            key = f"{'searching' if self.searching else 'heading'}:{self.label}>{action}"
            self.counts[key] = self.counts.get(key, 0) + 1

    def read_score(self, info: dict[str, Any]) -> None:
        """Note the frame (`info["frames"]`) once for each point the round's score rose by in this step."""
        self.scored_at += [int(info["frames"])] * max(0, int(info["score"]) - len(self.scored_at))


class Shadow(Watcher):
    """The teacher labels every frame of both sides' rounds (it never acts there), and with `teacher_acts` (phases
    of `TEACHER_PHASES`) performs its label instead of the network's in those frames of the network's rounds
    (`teacher_acted` counts them; the agreement counts are the network's own choices). Each round's final
    info gets its `shadow` counts and `scored_at` frames."""

    labels = True

    def __init__(self, teacher_acts: frozenset[str] = frozenset()) -> None:
        unknown = sorted(teacher_acts - set(TEACHER_PHASES))
        if unknown:
            raise ValueError(f"no teacher phase {unknown[0]!r}: teacher_acts takes {', '.join(TEACHER_PHASES)}")
        self.teacher_acts = teacher_acts
        self.slots: dict[int, SlotView] = {}

    def started(self, i: int, phase: str, info: dict[str, Any]) -> None:
        self.slots[i] = SlotView()
        self.slots[i].read(info, first=True)

    def acting(self, i: int, phase: str, action: str) -> str:
        view = self.slots[i]
        view.tally(action)
        hands_over = phase == "net" and self.teacher_acts and view.label is not None
        if hands_over and not self.teacher_acts.isdisjoint(view.phases()):
            view.counts["teacher_acted"] = view.counts.get("teacher_acted", 0) + 1
            return view.label  # type: ignore[return-value]
        return action

    def stepped(self, i: int, info: dict[str, Any]) -> None:
        self.slots[i].read(info)
        self.slots[i].read_score(info)

    def finished(self, i: int, info: dict[str, Any]) -> dict[str, Any]:
        view = self.slots[i]
        view.read_score(info)
        return {**info, "shadow": view.counts, "scored_at": view.scored_at}


def shadow_record(teacher_acts: frozenset[str]) -> Any:
    """`evaluate(record=)` for `Shadow`: a round's analysis, each side's counts and scoring frames."""
    acts = ",".join(sorted(teacher_acts)) or None

    def record(net: dict[str, Any], ref: dict[str, Any] | None) -> dict[str, Any]:
        row = {"shadow": net.get("shadow"), "scored_at": net.get("scored_at"), "teacher_acts": acts}
        if ref is not None:
            row.update(teacher_shadow=ref.get("shadow"), teacher_scored_at=ref.get("scored_at"))
        return {k: v for k, v in row.items() if v is not None}

    return record


def shadow_of(record: RoundRecord, key: str = "shadow") -> Any:
    """A field of a round's analysis (None where it has none)."""
    return (record.analysis or {}).get(key)


def shadow_summary(records: list[RoundRecord]) -> dict[str, Any] | None:
    """The shadow's figures over the rounds' `analysis` (None without a shadowed round): how often the network
    took the teacher's action, overall, while the teacher headed for a target and while it searched, each kind
    of disagreement, the heading frames by the teacher's target (`by_goal`, `by_view`), the share of frames
    where the teacher acted instead (`teacher_acts`), and where each side's frames went (`time_by_phase`)."""
    shadowed = [shadow_of(r) for r in records if shadow_of(r)]
    if not shadowed:
        return None
    total: dict[str, int] = {}
    for counts in shadowed:
        for key, value in counts.items():
            total[key] = total.get(key, 0) + value
    searching = total["search_frames"]
    phase_frames = {"heading": total["frames"] - searching, "searching": searching}
    goals = by_goal(total, phase_frames["heading"])
    summary: dict[str, Any] = {
        "rounds": len(shadowed),
        "frames": total["frames"],
        "agreement": total["agree"] / max(1, total["frames"]),
        "search_fraction": searching / max(1, total["frames"]),
        "agreement_searching": total["search_agree"] / searching if searching else None,
        "agreement_heading": (total["agree"] - total["search_agree"]) / (total["frames"] - searching)
        if total["frames"] > searching
        else None,
        "disagreements": {phase: _kinds(total, phase, frames) for phase, frames in phase_frames.items() if frames},
        "by_goal": goals,
        "by_view": by_view(goals),
    }
    if "teacher_acted" in total:  # the share of frames where the teacher acted instead (`teacher_acts`)
        summary["teacher_acted"] = total["teacher_acted"] / max(1, total["frames"])
    both = [r for r in records if shadow_of(r) and shadow_of(r, "teacher_shadow")]
    if both:
        summary["time_by_phase"] = time_by_phase(both)
    return summary


TEACHER_SCORE_BINS = ((0, 0), (1, 2), (3, 4), (5, None))  # `time_by_phase`'s rounds, by the teacher's score


def by_teacher_score(records: list[RoundRecord]) -> list[tuple[str, list[RoundRecord]]]:
    """`records` split by the teacher's score (`TEACHER_SCORE_BINS`: "0", "1-2", "3-4", "5+"), then "all" of
    them; bins without a round are left out."""
    groups = [(f"{low}" if low == high else f"{low}+" if high is None else f"{low}-{high}",
               [r for r in records if low <= (r.teacher_score or 0) <= (math.inf if high is None else high)])
              for low, high in TEACHER_SCORE_BINS]  # fmt: skip
    return [(name, group) for name, group in [*groups, ("all", records)] if group]


def phase_frames(counts: dict[str, int]) -> dict[str, int]:
    """One round's `shadow` counts (`lockstep.play_rounds`) as frames `searching` (the teacher knew no
    target), heading for a target `in_view` and `unseen` (out of view), and out of view by how long
    (`unseen_1-10`, …, `unseen_never`: `lockstep.goal_view`)."""
    out = {"searching": counts["search_frames"], "in_view": 0, "unseen": 0}
    for key, value in counts.items():
        parts = key.split(":")
        if parts[0] == "goal" and len(parts) == 3:  # "goal:DISTANCE:VIEW", not its ":agree"
            out["in_view" if parts[2] == "in_view" else "unseen"] += value
            if parts[2] != "in_view":
                out[parts[2]] = out.get(parts[2], 0) + value
    return out


def time_by_phase(records: list[RoundRecord]) -> list[dict[str, Any]]:
    """Where each side's frames went, the network's rounds against the teacher's own on the same seeds (rounds
    evaluated with `shadow` where the teacher played): for the rounds of each bin of the teacher's score
    (`by_teacher_score`), the rounds, and for each side (`net`, `teacher`) its points (`score`), per round its
    frames `searching`, `in_view` and `unseen` (`phase_frames`), and the median frames from the round's start
    or its last point to the next point (`median_gap`; None where no point came)."""
    rows = []
    for name, group in by_teacher_score(records):
        row: dict[str, Any] = {"teacher_score_bin": name, "rounds": len(group)}
        for side in ("net", "teacher"):
            key = "shadow" if side == "net" else "teacher_shadow"
            frames = [phase_frames(shadow_of(r, key) or {"search_frames": 0}) for r in group]
            scored = [shadow_of(r, "scored_at" if side == "net" else "teacher_scored_at") for r in group]
            gaps = [b - a for at in scored if at for a, b in itertools.pairwise([0, *at])]
            row[side] = {"score": sum(r.score if side == "net" else r.teacher_score or 0 for r in group),
                         **{k: sum(f[k] for f in frames) / len(group) for k in ("searching", "in_view", "unseen")},
                         "median_gap": statistics.median(gaps) if gaps else None}  # fmt: skip
        rows.append(row)
    return rows


def by_goal(total: dict[str, int], heading: int) -> list[dict[str, Any]]:
    """The heading frames by the teacher's target (`lockstep.goal_key` counts): for each distance bin and view
    (`in_view`, `unseen_1-10`, …), its `frames`, their `share` of the heading frames and the network's
    `agreement` there; nearest first, in view before out of view."""
    rows = []
    for key, frames in total.items():
        parts = key.split(":")
        if parts[0] != "goal" or len(parts) != 3:
            continue
        rows.append({"distance_m": parts[1], "view": parts[2], "frames": frames, "share": frames / max(1, heading),
                     "agreement": total.get(key + ":agree", 0) / frames})  # fmt: skip
    return sorted(rows, key=lambda row: (_low(row["distance_m"]), _view_order(row["view"])))


def _low(name: str) -> float:
    """A bin's lower end: "2-4" → 2, "8+" → 8, "unseen_11-25" → 11."""
    return float(name.removeprefix("unseen_").split("-")[0].rstrip("+"))


def _view_order(view: str) -> float:
    """In view first, then by frames unseen, never seen last."""
    return -1.0 if view == "in_view" else math.inf if view == "unseen_never" else _low(view)


def by_view(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`by_goal`'s rows summed over distance: for each view (`in_view`, `unseen_1-10`, …) its share of the
    heading frames, the agreement there, and its share of the heading frames where the network disagreed."""
    views: dict[str, list[float]] = {}
    for row in rows:
        n, a = views.setdefault(row["view"], [0, 0.0])
        views[row["view"]] = [n + row["frames"], a + row["frames"] * row["agreement"]]
    frames = sum(n for n, _ in views.values())
    wrong = sum(n - a for n, a in views.values())
    return [{"view": view, "frames": int(n), "share": n / max(1, frames), "agreement": a / n,
             "of_disagreements": (n - a) / wrong if wrong else 0.0}
            for view, (n, a) in sorted(views.items(), key=lambda kv: _view_order(kv[0]))]  # fmt: skip


def _kinds(total: dict[str, int], phase: str, frames: int) -> dict[str, float]:
    """Each kind of disagreement of `phase` ("heading:forward>turn_left" → "forward>turn_left") as a fraction
    of that phase's frames, the commonest first."""
    kinds = {key.split(":", 1)[1]: count / frames for key, count in total.items() if key.startswith(phase + ":")}
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]))


class TeacherMismatch(ValueError):
    """`evaluate(teacher_from=...)`: the teacher, replaying rounds of the file, did not play them as it says."""


def teacher_rounds_of(path: str) -> dict[int, dict[str, Any]]:
    """The teacher's rounds in an `evaluate` per-round file, by seed: {seed: {success, frames, score}} (rounds
    where the teacher did not play are left out)."""
    out = {}
    try:
        records = load_records(path)
    except (TypeError, ValueError) as exc:  # other fields, or not JSON
        raise ValueError(f"{path} is not an evaluation's per-round file: {exc}") from None
    for rec in records:
        if rec.teacher_success is not None:
            out[rec.seed] = {"success": bool(rec.teacher_success), "frames": rec.teacher_frames,
                             "score": rec.teacher_score}  # fmt: skip
    return out


def evaluate_with_analysis(sims: list[str], predictor: str, *, task: str, rounds: int, seed: int, agents: int = 16,
                           out: str | None = None, resume: bool = False, teacher_rounds: bool = True,
                           shadow: bool = False, teacher_acts: frozenset[str] = frozenset(),
                           teacher_from: str | None = None, **options: Any) -> dict[str, Any]:  # fmt: skip
    """`agent_client.evaluate.evaluate` with the analyses; its summary, with `shadow` (`shadow_summary`),
    `teacher_acts` and `teacher_from` where asked.

    With `shadow` the teacher also labels the network's own frames, without acting. With `teacher_acts` (phases
    of `TEACHER_PHASES`; it implies `shadow`) the teacher does act in the network's rounds, in the frames of
    those phases: what the network would score if it played as the teacher there. With `teacher_from`, the
    per-round file of an earlier evaluation that holds the teacher's rounds of these seeds, the teacher's
    fields are taken from it (the teacher's rounds follow from their seeds: same task, world, time limit and
    teacher, same rounds), and the teacher plays only the first `agents` rounds still to play, which must
    match the file's (else a `TeacherMismatch`, once they are recorded: they are real); a seed the file lacks
    is a `ValueError` before anything plays. An existing `out` with rounds of other `teacher_acts` is a
    `ValueError`. `options` go to `evaluate` as they are."""
    shadow = shadow or bool(teacher_acts)
    Shadow(teacher_acts)  # checks the phases before anything plays
    acts = ",".join(sorted(teacher_acts)) or None
    scratch = None
    if out is None:  # the analyses read the rounds back
        scratch = out = os.path.join(_scratch_dir(), "rounds.jsonl")
    earlier = load_records(out) if os.path.exists(out) and resume else []
    for rec in earlier:
        if shadow_of(rec, "teacher_acts") != acts:
            theirs = shadow_of(rec, "teacher_acts") or "no phase"
            raise ValueError(f"{out} has rounds where the teacher acted in {theirs}, not {acts or 'none'}")
    common = {"task": task, "seed": seed, "agents": agents, **options}
    if shadow:
        common.update(watch=lambda: Shadow(teacher_acts), record=shadow_record(teacher_acts))
    try:
        if not teacher_from:
            summary = evaluate(sims, predictor, rounds=rounds, out=out, resume=resume, teacher_rounds=teacher_rounds,
                               **common)  # fmt: skip
        else:
            if not teacher_rounds:
                raise ValueError("teacher_from gives the teacher's rounds; teacher_rounds=False asks for none")
            summary = _from_earlier(sims, predictor, teacher_from, rounds, out, resume, {r.round for r in earlier},
                                    common)  # fmt: skip
        records = load_records(out)
    finally:
        if scratch:
            if os.path.exists(scratch):
                os.remove(scratch)
            os.rmdir(os.path.dirname(scratch))
    if shadow:
        summary["shadow"] = shadow_summary(records)
    if acts:
        summary["teacher_acts"] = acts
    return summary


def _scratch_dir() -> str:
    return tempfile.mkdtemp(prefix="activenav-shadow-")


def _from_earlier(sims: list[str], predictor: str, teacher_from: str, rounds: int, out: str, resume: bool,
                  done: set[int], common: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """`evaluate_with_analysis(teacher_from=)`: the first `agents` rounds to play with the teacher, checked
    against the file, then the rest without it, their teacher's fields taken from the file."""
    known = teacher_rounds_of(teacher_from)
    seed, agents = common["seed"], common["agents"]
    todo = [r for r in range(rounds) if r not in done]
    missing = [seed + r for r in todo if seed + r not in known]
    if missing:
        raise ValueError(f"{teacher_from} has no teacher round of seed {missing[0]} ({len(missing)} of the "
                         f"{len(todo)} seeds to play are missing)")  # fmt: skip
    first, frames, wall = todo[:agents], 0.0, 0.0

    def timed(**phase: Any) -> dict[str, Any]:
        """One `evaluate` call; its simulator frames and seconds added to the run's."""
        nonlocal frames, wall
        started = time.perf_counter()
        summary = evaluate(sims, predictor, out=out, **phase, **common)
        took = time.perf_counter() - started
        frames, wall = frames + (summary["frames_per_s"] or 0) * took, wall + took
        return summary

    if first:
        timed(rounds=first[-1] + 1, resume=resume)
        replayed = {r.round: r for r in load_records(out)}
        mismatches = []
        for r in first:
            rec = replayed[r]
            ours = {"success": bool(rec.teacher_success), "frames": rec.teacher_frames, "score": rec.teacher_score}
            if known[seed + r] != ours:
                mismatches.append(f"seed {seed + r}: the file's teacher {known[seed + r]}, this one's {ours}")
        if mismatches:
            raise TeacherMismatch(f"{teacher_from} does not hold this evaluation's teacher rounds (another task, "
                                  f"world, time limit or teacher?): {len(mismatches)} of the {len(first)} rounds "
                                  f"replayed differ; {mismatches[0]}")  # fmt: skip
    rest = timed(rounds=rounds, resume=True, teacher_rounds=False)
    records = load_records(out)
    for rec in records:  # the teacher's fields from the file, where it did not play here
        if rec.teacher_success is None and rec.seed in known:
            theirs = known[rec.seed]
            rec.teacher_success, rec.teacher_frames = theirs["success"], theirs["frames"]
            rec.teacher_score = theirs["score"]
    atomic_write(out, "".join(json.dumps(asdict(rec)) + "\n" for rec in records).encode())
    summary = summarise(records, common["task"], "success_rate" in rest, rest["time_limit"])
    summary["policy"] = rest["policy"]
    summary["frames_per_s"] = frames / wall if wall > 0 and frames else None
    summary["teacher_from"] = {"file": teacher_from, "replayed": len(first)}
    return summary
