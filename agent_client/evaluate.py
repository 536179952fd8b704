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

import json
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

from tqdm import tqdm

from agent_client.links import PredictorLink, SimVecLink, require_same_world
from agent_client.lockstep import WATCH_NOTHING, PredictorLost, Watcher, in_threads, play_rounds, spread
from agent_client.policy import ARGMAX, Policy
from agent_client.stats import wilson_interval

T = TypeVar("T")
Job = tuple[int, int]  # (round index, seed)
Finished = tuple[int, int, dict[str, Any], dict[str, Any] | None]  # what `play_rounds` hands to `done`
RoundPlayer = Callable[[list[Job], int], tuple[list[Finished], int]]
"""Plays jobs at a time limit elsewhere (`ray_backend`): the rounds' final infos, and the frames played."""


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
    # what a watcher recorded of the round (`evaluate(watch=)`: the research wing's analyses), else None
    analysis: dict[str, Any] | None = None
    # the evaluation protocol it was played under (`protocol_of`): rounds of other protocols do not compare
    protocol: dict[str, Any] | None = None


PROTOCOL_VERSION = 1  # of the evaluation protocol: seeds, time limits, metrics; a change to any is a new version


def protocol_of(task: str, time_limit: int, teacher: str, world: dict[str, Any], has_success: bool) -> dict[str, Any]:
    """What a round's figures depend on besides the policy: the protocol's version, the task, its time limit,
    the teacher on the same seeds, the simulator's world, and the metric (success, or the score)."""
    return {"version": PROTOCOL_VERSION, "task": task, "time_limit": time_limit, "teacher": teacher, "world": world,
            "metric": "success" if has_success else "score"}  # fmt: skip


# fields of the per-round files of before, now the `analysis` of their records (where not None)
ANALYSIS_FIELDS = ("shadow", "teacher_shadow", "scored_at", "teacher_scored_at", "teacher_acts")


def evaluate(
    sims: list[str],
    predictor: str | PredictorLink,
    *,
    task: str,
    rounds: int,
    seed: int,
    agents: int = 16,
    time_limit_fraction: float = 1.0,
    teacher: str = "memory",
    teacher_rounds: bool = True,
    policy: Policy = ARGMAX,
    out: str | None = None,
    resume: bool = False,
    progress: bool = True,
    watch: Callable[[], Watcher] | None = None,
    record: Callable[[dict[str, Any], dict[str, Any] | None], dict[str, Any] | None] | None = None,
    players: Sequence[RoundPlayer] | None = None,
) -> dict[str, Any]:
    """Play `rounds` rounds, the network acting by `policy`; returns the summary (and writes per-round JSON
    lines to `out`).

    `predictor` is a prediction server's address, or a link of the caller's that answers `model_info` and
    `predict_batch` as `PredictorLink` does (`policy_eval.PolicyLink`: a policy of one's own).
    With `teacher_rounds=False` only the network plays (half the frames; the teacher's fields are None).
    `watch()` makes the `lockstep.Watcher` of each lock-step vector (the rounds' analysis: it may replace the
    network's actions), and `record(net_info, teacher_info)` the `analysis` of each round's record from the
    infos the watcher finished. With `players`, those play the rounds, `agents` at a time each, instead of
    this process's lock-step vectors (the same rounds: each is a function of its seed). An existing `out`
    without `resume`, or with rounds of another policy, is a `ValueError`.
    """
    if players and (watch or record):
        raise ValueError("an analysis (watch, record) runs in this process: play without players")
    records = _resumed(out, resume, policy)
    todo = [r for r in range(rounds) if r not in records]
    # one lock-step vector per simulator, the agents spread over them
    links = [SimVecLink(address, name="evaluator") for address in sims[:agents]]
    slots = spread(agents, len(links))
    own = isinstance(predictor, str)  # else a link of the caller's (`policy_eval.PolicyLink`), shared and not closed
    pred_link = PredictorLink(predictor, name="evaluator") if isinstance(predictor, str) else predictor
    info = pred_link.model_info()
    require_same_world(links[0], info)
    full_limit = links[0].time_limit(task)
    limit = max(1, int(round(full_limit * time_limit_fraction)))
    protocol = protocol_of(task, limit, teacher, links[0].world, links[0].has_success[task])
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
        played = ref is not None
        row = RoundRecord(
            r,
            round_seed,
            bool(net["success"]),
            net["frames"],
            net["score"],
            net["collisions"],
            bool(ref["success"]) if played else None,
            ref["frames"] if played else None,
            ref["score"] if played else None,
            str(policy),
            record(net, ref) if record else None,
            protocol,
        )
        with lock:
            records[r] = row
            if sink:
                sink.write(json.dumps(asdict(row)) + "\n")
                sink.flush()
            bar.update(1)

    def run_remote(i: int) -> int:
        """Player i plays `agents` rounds at a time (elsewhere: `ray_backend`) until none is left."""
        steps = 0
        try:
            while jobs := take_some(take, agents):
                finished, played = players[i](jobs, limit)  # type: ignore[index]
                for args in finished:
                    done(*args)
                steps += played
        except BaseException:
            failed.set()
            raise
        return steps

    def run(i: int) -> int:
        # its own predictor connection per simulator: predict_batch calls of two vectors interleave freely
        pred = PredictorLink(predictor, name=f"evaluator{i}") if i and isinstance(predictor, str) else pred_link
        try:
            return play_rounds(links[i], pred, task, take, done, slots=slots[i], time_limit=limit, teacher=teacher,
                               teacher_rounds=teacher_rounds, policy=policy,
                               watcher=watch() if watch else WATCH_NOTHING)  # fmt: skip
        except BaseException:
            failed.set()
            raise
        finally:
            if pred is not pred_link:
                pred.close()

    try:
        queue[:] = todo
        steps = sum(in_threads(len(players), run_remote) if players else in_threads(len(links), run))
    except Exception as exc:  # Ctrl-C and the like pass through as they are
        where = f"; {len(records)} finished rounds are in {out}, rerun with --resume" if out else ""
        if isinstance(exc, PredictorLost):
            raise PredictorLost(f"the predictor at {predictor} went away: {exc}{where}") from None
        raise RuntimeError(f"evaluation stopped: {exc}{where}") from exc
    finally:
        bar.close()
        if sink:
            sink.close()
        for link in (*links, *([pred_link] if own else [])):
            link.close()
    elapsed = time.perf_counter() - started
    summary = summarise(list(records.values()), task, links[0].has_success[task], limit)
    summary["policy"] = str(policy)
    # simulator frames (the network's rounds and the teacher's) per second of this run
    summary["frames_per_s"] = steps / elapsed if elapsed > 0 and steps else None
    return summary


def take_some(take: Callable[[], T | None], most: int) -> list[T]:
    """Up to `most` items from `take()`, stopping at its first None."""
    items = []
    while len(items) < most and (item := take()) is not None:
        items.append(item)
    return items


def _resumed(out: str | None, resume: bool, policy: Policy) -> dict[int, RoundRecord]:
    """The rounds already in `out`, by round (none without a file); an existing `out` without `resume`, or with
    rounds of another policy, is a `ValueError`."""
    records: dict[int, RoundRecord] = {}
    if out and os.path.exists(out):
        if not resume:
            raise ValueError(f"{out} exists; pass --resume to continue it or choose another --out")
        for rec in load_records(out):
            if rec.policy != str(policy):
                raise ValueError(f"{out} has rounds of the {rec.policy} policy, not {policy}")
            records[rec.round] = rec
    return records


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
    return summary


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
    """The rounds of a JSON-lines file written by `evaluate` (a file of before keeps its analysis fields, as
    `analysis`)."""
    with open(path) as fh:
        return [_record(json.loads(line)) for line in fh if line.strip()]


def _record(row: dict[str, Any]) -> RoundRecord:
    old = {key: row.pop(key) for key in ANALYSIS_FIELDS if key in row}
    if any(value is not None for value in old.values()) and row.get("analysis") is None:
        row["analysis"] = {key: value for key, value in old.items() if value is not None}
    return RoundRecord(**row)
