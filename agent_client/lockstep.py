"""Lock-step rounds: K rounds of one client played as one vector, one simulator message and one batched
prediction per tick, instead of K threads each doing its own ping-pong.

A slot plays a job (a round index and its seed): first the network's round, then the teacher's round on the
same seed (for evaluation), and takes the next job when both are done. Every tick, the frames of the slots
in a network round go to the predictor as one `predict_batch`, every slot's action goes to the simulator as
one `step_many`, and finished rounds restart with one `reset_many` per kind of round. The outcome of each
round is the one the threaded path gives (the same seed, the same deterministic argmax policy).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent_client.links import PredictorLink, SimVecLink


class PredictorLost(RuntimeError):
    """The prediction server went away during the run."""


@dataclass
class _Slot:
    job: tuple[int, int]  # (round index, seed)
    phase: str = "net"  # "net", then "teacher", then the slot takes the next job
    label: str | None = None  # the teacher's action for the current frame (teacher rounds)
    net_info: dict[str, Any] = field(default_factory=dict)


def play_rounds(
    sim: SimVecLink,
    predictor: PredictorLink,
    task: str,
    take: Callable[[], tuple[int, int] | None],
    done: Callable[[int, int, dict[str, Any], dict[str, Any] | None], None],
    *,
    slots: int,
    time_limit: int,
    teacher: str = "memory",
    teacher_rounds: bool = True,
) -> int:
    """Play jobs from `take()` (None: no more) in `slots` lock-step rounds until none is left.

    For each job, `done(round, seed, net_info, teacher_info)` gets the final infos of the network's round
    and of the teacher's round on the same seed (None with `teacher_rounds=False`: only the network plays,
    for curve points whose teacher figures are known). Returns the simulator frames played. A dropped simulator
    session is reconnected and the rounds in flight start over (a second drop before the next successful step
    is raised); a lost predictor raises `PredictorLost`.
    """
    active: dict[int, _Slot] = {}
    for i in range(slots):
        job = take()
        if job is None:
            break
        active[i] = _Slot(job)
    if not active:
        return 0
    n = len(active)
    frames_played = 0
    frames = _reset_vector(sim, task, active, n, time_limit, teacher)
    retried = False
    while active:
        nets = [i for i, s in active.items() if s.phase == "net"]
        actions: list[str | None] = [None] * n
        if nets:
            try:
                results = predictor.predict_batch(frames[nets])
            except ConnectionError as exc:
                raise PredictorLost(str(exc)) from None
            for i, result in zip(nets, results, strict=True):
                actions[i] = result["action"]
        for i, slot in active.items():
            if slot.phase == "teacher":
                actions[i] = slot.label
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # the rounds in flight start over
            for slot in active.values():
                slot.phase = "net"
            frames = _reset_vector(sim, task, active, n, time_limit, teacher)
            continue
        frames, _, terminated, truncated, infos = result
        frames_played += len(active)
        restart: dict[int, _Slot] = {}
        for i, slot in list(active.items()):
            info = infos[i]
            assert info is not None
            if not (terminated[i] or truncated[i]):
                slot.label = info.get("teacher_action")
                continue
            if slot.phase == "net" and teacher_rounds:
                slot.net_info, slot.phase = info, "teacher"
                restart[i] = slot
                continue
            if slot.phase == "net":
                done(*slot.job, info, None)
            else:
                done(*slot.job, slot.net_info, info)
            job = take()
            if job is None:
                del active[i]
            else:
                active[i] = restart[i] = _Slot(job)
        if restart:
            frames = frames.copy()
            for i, frame in _restart(sim, task, restart, time_limit, teacher).items():
                frames[i] = frame
    return frames_played


def step_or_reconnect(sim: SimVecLink, actions: list[str | None], retried: bool) -> Any:
    """`sim.step_many(actions)`, or None after reconnecting a dropped session (the caller then restarts the
    rounds in flight); a drop right after a reconnect (`retried`) is raised."""
    try:
        return sim.step_many(actions)
    except ConnectionError:
        if retried:
            raise  # dropped again right after reconnecting: give up
        sim.reconnect()
        return None


def _reset_vector(
    sim: SimVecLink, task: str, active: dict[int, _Slot], n: int, time_limit: int, teacher: str
) -> np.ndarray:
    """Make the session's vector of `n` environments, every active slot's network round starting; a retired
    slot's environment is a placeholder that is never stepped."""
    seeds = [active[i].job[1] if i in active else 0 for i in range(n)]
    frames, _ = sim.reset_many(task, seeds, teacher=teacher, time_limit=time_limit)
    return frames.copy()  # decoded frames are read-only views of the reply


def _restart(sim: SimVecLink, task: str, slots: dict[int, _Slot], time_limit: int, teacher: str) -> dict[int, Any]:
    """Start the rounds of `slots` (network rounds unlabelled, teacher rounds labelled), one `reset_many` per
    kind; the new frame of each slot."""
    out: dict[int, Any] = {}
    for phase in ("net", "teacher"):
        group = sorted(i for i, s in slots.items() if s.phase == phase)
        if not group:
            continue
        frames, infos = sim.reset_many(task, [slots[i].job[1] for i in group], indices=group, teacher=teacher,
                                       label=phase == "teacher", time_limit=time_limit)  # fmt: skip
        for j, i in enumerate(group):
            slots[i].label = infos[j].get("teacher_action")
            out[i] = frames[j]
    return out
