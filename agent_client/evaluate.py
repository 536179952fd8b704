"""Evaluation: the network drives, and the teacher plays the same seeds for comparison.

Round r of an evaluation with seed S is the round with seed S + r. K agents play in lock-step as one vector
per simulator (`lockstep.play_rounds`: one `step_many` and one `predict_batch` per tick), all sharing one
predictor. Every finished round is appended to a
JSON-lines file at once, so a killed evaluation keeps its rounds and `--resume` plays only the rest.
Success at a shorter time limit is read off the same rounds (a round's actions follow from its seed, whether
the agent takes the argmax or draws from the network's output, and a limit only cuts a round short), which
gives the success-versus-time-limit curve of the paper's Figure 9.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import statistics
import threading
import time
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

from tqdm import tqdm

from agent_client.links import PredictorLink, SimVecLink, require_same_world
from agent_client.lockstep import TEACHER_PHASES, PredictorLost, in_threads, play_rounds, spread
from agent_client.policy import ARGMAX, Policy
from agent_client.stats import wilson_interval


@dataclass
class RoundRecord:
    """One round, played by the network and by the teacher on the same seed."""

    round: int
    seed: int
    success: bool
    frames: int
    score: int
    collisions: int
    teacher_success: bool | None  # None: the teacher did not play (`evaluate(..., teacher_rounds=False)`)
    teacher_frames: int | None
    teacher_score: int | None
    policy: str = "argmax"  # how the network's output became actions (`agent_client.policy`)
    # `shadow=True`: the teacher labelled the network's own frames (`lockstep.play_rounds`' counts, each kind of
    # disagreement among them), else None
    shadow: dict[str, int] | None = None
    # with `shadow`, and where the teacher played here (not `teacher_from`): its own round counted the same way
    teacher_shadow: dict[str, int] | None = None
    # with `shadow`: the frame at which each point of the score came (eat_disks: each disk eaten), each side's
    scored_at: list[int] | None = None
    teacher_scored_at: list[int] | None = None
    # the teacher's phases where it acted in the network's round (`evaluate(teacher_acts=)`), comma-separated
    teacher_acts: str | None = None


def evaluate(
    sims: list[str],
    predictor: str,
    *,
    task: str,
    rounds: int,
    seed: int,
    agents: int = 16,
    time_limit_fraction: float = 1.0,
    teacher: str = "memory",
    teacher_rounds: bool = True,
    policy: Policy = ARGMAX,
    shadow: bool = False,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    teacher_from: str | None = None,
    teacher_acts: frozenset[str] = frozenset(),
) -> dict[str, Any]:
    """Play `rounds` rounds, the network acting by `policy`; returns the summary (and writes per-round JSON
    lines to `out`).

    With `teacher_rounds=False` only the network plays (half the frames; the teacher's fields are None).
    With `teacher_from`, the per-round file of an earlier evaluation that holds the teacher's rounds of these
    seeds, the teacher's fields are taken from it (the teacher's rounds follow from their seeds: same task,
    world, time limit and teacher, same rounds), and the teacher plays only the first `agents` rounds still to
    play, which must match the file's (else a `TeacherMismatch`, once they are recorded: they are real); a
    seed the file lacks is a `ValueError` before anything plays. The summary's `teacher_from` says so.
    With `shadow` the teacher also labels the network's own frames, without acting, and the summary says how
    often the network acted as the teacher would have (`shadow`: over all frames and while it searched).
    With `teacher_acts` (phases of `lockstep.TEACHER_PHASES`; it implies `shadow`) the teacher does act in
    the network's rounds, in the frames of those phases (`lockstep.play_rounds`): what the network would
    score if it played as the teacher there, a measure of what those frames cost it.
    An existing `out` without `resume`, or with rounds of another policy or other `teacher_acts`, is a
    `ValueError`.
    """
    unknown = sorted(teacher_acts - set(TEACHER_PHASES))
    if unknown:
        raise ValueError(f"no teacher phase {unknown[0]!r}: teacher_acts takes {', '.join(TEACHER_PHASES)}")
    shadow = shadow or bool(teacher_acts)
    acts = ",".join(sorted(teacher_acts)) or None
    records: dict[int, RoundRecord] = {}
    if out and os.path.exists(out):
        if not resume:
            raise ValueError(f"{out} exists; pass --resume to continue it or choose another --out")
        for rec in load_records(out):
            if rec.policy != str(policy):
                raise ValueError(f"{out} has rounds of the {rec.policy} policy, not {policy}")
            if rec.teacher_acts != acts:
                raise ValueError(f"{out} has rounds where the teacher acted in {rec.teacher_acts or 'no phase'}, "
                                 f"not {acts or 'none'}")  # fmt: skip
            records[rec.round] = rec
    todo = [r for r in range(rounds) if r not in records]
    known = teacher_rounds_of(teacher_from) if teacher_from else {}
    if teacher_from:
        missing = [seed + r for r in todo if seed + r not in known]
        if missing:
            raise ValueError(f"{teacher_from} has no teacher round of seed {missing[0]} ({len(missing)} of the "
                             f"{len(todo)} seeds to play are missing)")  # fmt: skip
        if not teacher_rounds:
            raise ValueError("teacher_from gives the teacher's rounds; teacher_rounds=False asks for none")
    # the teacher plays every round, or (teacher_from) the first `agents` to check the file against, then none
    phases = [(todo, teacher_rounds)] if not known else [(todo[:agents], True), (todo[agents:], False)]
    mismatches: list[str] = []
    # one lock-step vector per simulator, the agents spread over them
    links = [SimVecLink(address, name="evaluator") for address in sims[:agents]]
    slots = spread(agents, len(links))
    pred_link = PredictorLink(predictor, name="evaluator")
    info = pred_link.model_info()
    require_same_world(links[0], info)
    full_limit = links[0].time_limit(task)
    limit = max(1, int(round(full_limit * time_limit_fraction)))
    queue: list[int] = []  # the current phase's rounds still to start
    lock = threading.Lock()
    failed = threading.Event()  # one vector failed: the others take no new rounds
    sink = open(out, "a") if out else None  # noqa: SIM115 - closed in the finally below
    bar = tqdm(total=rounds, initial=rounds - len(todo), desc=f"evaluate {task}", unit="round", disable=not progress)
    started = time.perf_counter()

    def take() -> tuple[int, int] | None:
        with lock:
            if failed.is_set() or not queue:
                return None
            r = queue.pop(0)
            return r, seed + r

    def done(r: int, round_seed: int, net: dict[str, Any], ref: dict[str, Any] | None) -> None:
        if ref is None and known:
            ref = known[round_seed]
        elif ref is not None and known:
            theirs, ours = known[round_seed], {"success": bool(ref["success"]), "frames": ref["frames"],
                                               "score": ref["score"]}  # fmt: skip
            if theirs != ours:
                mismatches.append(f"seed {round_seed}: the file's teacher {theirs}, this one's {ours}")
        played = ref is not None
        record = RoundRecord(r, round_seed, bool(net["success"]), net["frames"], net["score"], net["collisions"],
                             bool(ref["success"]) if played else None, ref["frames"] if played else None,
                             ref["score"] if played else None, str(policy), net.get("shadow"),
                             ref.get("shadow") if played else None, net.get("scored_at"),
                             ref.get("scored_at") if played else None, acts)  # fmt: skip
        with lock:
            records[r] = record
            if sink:
                sink.write(json.dumps(asdict(record)) + "\n")
                sink.flush()
            bar.update(1)

    def run(i: int, with_teacher: bool) -> int:
        # its own predictor connection per simulator: predict_batch calls of two vectors interleave freely
        pred = pred_link if i == 0 else PredictorLink(predictor, name=f"evaluator{i}")
        try:
            return play_rounds(links[i], pred, task, take, done, slots=slots[i], time_limit=limit, teacher=teacher,
                               teacher_rounds=with_teacher, policy=policy, shadow=shadow,
                               teacher_acts=teacher_acts)  # fmt: skip
        except BaseException:
            failed.set()
            raise
        finally:
            if i:
                pred.close()

    try:
        steps = 0
        for jobs, with_teacher in phases:
            queue[:] = jobs
            steps += sum(in_threads(len(links), partial(run, with_teacher=with_teacher)))
            if mismatches:
                raise TeacherMismatch(f"{teacher_from} does not hold this evaluation's teacher rounds (another "
                                      f"task, world, time limit or teacher?): {len(mismatches)} of the "
                                      f"{len(jobs)} rounds replayed differ; {mismatches[0]}")  # fmt: skip
    except TeacherMismatch:
        raise
    except Exception as exc:  # Ctrl-C and the like pass through as they are
        where = f"; {len(records)} finished rounds are in {out}, rerun with --resume" if out else ""
        if isinstance(exc, PredictorLost):
            raise PredictorLost(f"the predictor at {predictor} went away: {exc}{where}") from None
        raise RuntimeError(f"evaluation stopped: {exc}{where}") from exc
    finally:
        bar.close()
        if sink:
            sink.close()
        for link in (*links, pred_link):
            link.close()
    elapsed = time.perf_counter() - started
    summary = summarise(list(records.values()), task, links[0].has_success[task], limit)
    summary["policy"] = str(policy)
    if acts:
        summary["teacher_acts"] = acts
    if teacher_from:
        summary["teacher_from"] = {"file": teacher_from, "replayed": len(phases[0][0])}
    # simulator frames (the network's rounds and the teacher's) per second of this run
    summary["frames_per_s"] = steps / elapsed if elapsed > 0 and steps else None
    return summary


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


def summarise(records: list[RoundRecord], task: str, has_success: bool, limit: int) -> dict[str, Any]:
    """Success rate with a 95 % Wilson interval (or disks eaten), frames, collisions, the teacher's score."""
    n = len(records)
    wins = [r for r in records if r.success]
    taught = n > 0 and all(r.teacher_success is not None for r in records)
    teacher_wins = sum(bool(r.teacher_success) for r in records)
    low, high = wilson_interval(len(wins), n)
    summary: dict[str, Any] = {
        "task": task,
        "rounds": n,
        "time_limit": limit,
        "collisions_per_round": sum(r.collisions for r in records) / max(n, 1),
    }
    if has_success:
        summary.update(
            success_rate=len(wins) / max(n, 1),
            success_ci95=[low, high],
            mean_frames_to_success=sum(r.frames for r in wins) / len(wins) if wins else None,
            teacher_success_rate=teacher_wins / n if taught else None,
        )
    else:
        summary.update(
            disks_eaten=sum(r.score for r in records),
            disks_per_round=sum(r.score for r in records) / max(n, 1),
            teacher_disks_eaten=sum(r.teacher_score or 0 for r in records) if taught else None,
        )
    shadowed = [r.shadow for r in records if r.shadow]
    if shadowed:
        total: dict[str, int] = {}
        for counts in shadowed:
            for key, value in counts.items():
                total[key] = total.get(key, 0) + value
        searching = total["search_frames"]
        phase_frames = {"heading": total["frames"] - searching, "searching": searching}
        goals = by_goal(total, phase_frames["heading"])
        summary["shadow"] = {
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
            summary["shadow"]["teacher_acted"] = total["teacher_acted"] / max(1, total["frames"])
        both = [r for r in records if r.shadow and r.teacher_shadow]
        if both:
            summary["shadow"]["time_by_phase"] = time_by_phase(both)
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
            frames = [phase_frames((r.shadow if side == "net" else r.teacher_shadow) or {"search_frames": 0})
                      for r in group]  # fmt: skip
            scored = [r.scored_at if side == "net" else r.teacher_scored_at for r in group]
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


def success_curve(records: list[RoundRecord], limit: int, fractions: list[float]) -> list[dict[str, float]]:
    """Success rate at each fraction of the time limit, read off full-length rounds."""
    rows = []
    for f in fractions:
        cut = f * limit
        net = sum(r.success and r.frames <= cut for r in records) / max(len(records), 1)
        ref = sum(bool(r.teacher_success) and (r.teacher_frames or 0) <= cut for r in records) / max(len(records), 1)
        rows.append({"fraction": f, "frames": cut, "success_rate": net, "teacher_success_rate": ref})
    return rows


def load_records(path: str) -> list[RoundRecord]:
    """The rounds of a JSON-lines file written by `evaluate`."""
    with open(path) as fh:
        return [RoundRecord(**json.loads(line)) for line in fh if line.strip()]
