"""Playing rounds: the one module that does it, for collection, evaluation and the demo.

- `play_rounds` (evaluation) and `record_rounds` (collection): K rounds of one client played in lock-step as
  one vector, one simulator message (and one batched prediction) per tick, instead of K threads each doing
  its own ping-pong; a dropped simulator session is reconnected and the rounds in flight start over, once
  (`step_or_reconnect`).
- `play_policy_round` and `play_teacher_round`: one round on a single-environment session (videos, tests).
- `in_threads`: one such loop per simulator connection, the first failure raised.

A slot plays a job (a round index and its seed): first the network's round, then the teacher's round on the
same seed (for evaluation), and takes the next job when both are done. Every tick, the frames of the slots
in a network round go to the predictor as one `predict_batch`, every slot's action goes to the simulator as
one `step_many`, and finished rounds restart with one `reset_many` per kind of round. The outcome of each
round is the one the threaded path gives (the same seed, the same policy: the argmax, or draws seeded by the
round's seed alone, `agent_client.policy`). A recurrent model's memory (`links.Memory`) is each slot's own: it
goes out with the slot's frame and comes back with its answer, and a new round starts without one.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent_client.links import Memory, PredictorLink, SimLink, SimVecLink
from agent_client.policy import ARGMAX, Policy
from protocol.dataset import NO_GOAL


class PredictorLost(RuntimeError):
    """The prediction server went away during the run."""


class Watcher:
    """What an analysis sees of the rounds `play_rounds` plays (the research wing's shadow is one): each round's
    start and every frame's info, the action about to be performed on each frame, which it may replace (the
    teacher's, say), and each round's end. Slot `i` is one environment of the vector; `phase` is "net" (the
    network's round) or "teacher" (the teacher's, on the same seed). This one watches nothing."""

    labels = False  # whether every round is played labelled, with the teacher's target (`teacher_goal`)

    def started(self, i: int, phase: str, info: dict[str, Any]) -> None:
        """Slot `i` starts a round (its first frame's `info`), or starts it over after a reconnect."""

    def acting(self, i: int, phase: str, action: str) -> str:
        """The action chosen for slot `i`'s frame; returns the one performed (only a network's can change)."""
        return action

    def stepped(self, i: int, info: dict[str, Any]) -> None:
        """Slot `i`'s round went on to a frame whose info is `info`."""

    def finished(self, i: int, info: dict[str, Any]) -> dict[str, Any]:
        """Slot `i`'s round ended with `info`; returns the info to report (the watcher may add its fields)."""
        return info


WATCH_NOTHING = Watcher()


@dataclass
class _Slot:
    """One environment of the vector: the job it plays and where it stands."""

    job: tuple[int, int]  # (round index, seed)
    phase: str = "net"  # "net", then "teacher", then the slot takes the next job
    label: str | None = None  # the teacher's action for the current frame (teacher rounds, labelled rounds)
    net_info: dict[str, Any] = field(default_factory=dict)
    rng: np.random.Generator | None = None  # the policy's draws for the network's round (None: argmax)
    memory: Memory | None = None  # a recurrent model's state after the round's last frame (None: none yet)
    taken: str | None = None  # the action performed at the last frame where it was not the model's answer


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
    policy: Policy = ARGMAX,
    watcher: Watcher = WATCH_NOTHING,
) -> int:
    """Play jobs from `take()` (None: no more) in `slots` lock-step rounds until none is left; the network
    acts by `policy` (unless `watcher` replaces an action). A model whose state carries the action taken is
    told the one performed wherever it was not its answer (`PredictorLink.predict_batch`'s `taken`).

    For each job, `done(round, seed, net_info, teacher_info)` gets the final infos of the network's round
    and of the teacher's round on the same seed (None with `teacher_rounds=False`: only the network plays,
    for curve points whose teacher figures are known), as `watcher.finished` returns them.
    Returns the simulator frames played. A dropped simulator session is reconnected and the rounds in flight
    start over (a second drop before the next successful step is raised); a lost predictor raises
    `PredictorLost`.
    """
    active: dict[int, _Slot] = {}
    for i in range(slots):
        job = take()
        if job is None:
            break
        active[i] = _Slot(job, rng=policy.rng(job[1]))
    if not active:
        return 0
    n = len(active)
    frames_played = 0
    frames = _reset_vector(sim, task, active, n, time_limit, teacher, watcher)
    retried = False
    while active:
        nets = [i for i, s in active.items() if s.phase == "net"]
        actions: list[str | None] = [None] * n
        if nets:
            try:
                results = predictor.predict_batch(frames[nets], memory=[active[i].memory for i in nets],
                                                  taken=[active[i].taken for i in nets])  # fmt: skip
            except ConnectionError as exc:
                raise PredictorLost(str(exc)) from None
            for i, result in zip(nets, results, strict=True):
                slot = active[i]
                action = watcher.acting(i, "net", policy.act(result, slot.rng))
                slot.memory = result.get("memory")
                slot.taken = action if action != result["action"] else None
                actions[i] = action
        for i, slot in active.items():
            if slot.phase == "teacher":
                actions[i] = slot.label
                watcher.acting(i, "teacher", slot.label)  # type: ignore[arg-type]
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # the rounds in flight start over
            for slot in active.values():
                slot.phase, slot.rng, slot.memory, slot.taken = "net", policy.rng(slot.job[1]), None, None
            frames = _reset_vector(sim, task, active, n, time_limit, teacher, watcher)
            continue
        frames, _, terminated, truncated, infos = result
        frames_played += len(active)
        restart: dict[int, _Slot] = {}
        for i, slot in list(active.items()):
            info = infos[i]
            assert info is not None
            if not (terminated[i] or truncated[i]):
                slot.label = info.get("teacher_action")
                watcher.stepped(i, info)
                continue
            info = watcher.finished(i, info)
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
                active[i] = restart[i] = _Slot(job, rng=policy.rng(job[1]))
        if restart:
            frames = frames.copy()
            for i, frame in _restart(sim, task, restart, time_limit, teacher, watcher).items():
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
    sim: SimVecLink, task: str, active: dict[int, _Slot], n: int, time_limit: int, teacher: str, watcher: Watcher
) -> np.ndarray:
    """Make the session's vector of `n` environments, every active slot's network round starting (labelled
    where the watcher reads labels); a retired slot's environment is a placeholder that is never stepped."""
    seeds = [active[i].job[1] if i in active else 0 for i in range(n)]
    labels = watcher.labels
    frames, infos = sim.reset_many(task, seeds, teacher=teacher, time_limit=time_limit, label=labels, goal=labels)
    for i, slot in active.items():
        slot.label = infos[i].get("teacher_action")
        watcher.started(i, "net", infos[i])
    return frames.copy()  # decoded frames are read-only views of the reply


def _restart(sim: SimVecLink, task: str, slots: dict[int, _Slot], time_limit: int, teacher: str,
             watcher: Watcher) -> dict[int, Any]:  # fmt: skip
    """Start the rounds of `slots` (teacher rounds labelled, network rounds where the watcher reads labels; then
    both know the teacher's target), one `reset_many` per kind; the new frame of each slot."""
    out: dict[int, Any] = {}
    for phase in ("net", "teacher"):
        group = sorted(i for i, s in slots.items() if s.phase == phase)
        if not group:
            continue
        frames, infos = sim.reset_many(task, [slots[i].job[1] for i in group], indices=group, teacher=teacher,
                                       label=phase == "teacher" or watcher.labels, goal=watcher.labels,
                                       time_limit=time_limit)  # fmt: skip
        for j, i in enumerate(group):
            slots[i].label = infos[j].get("teacher_action")
            watcher.started(i, phase, infos[j])
            out[i] = frames[j]
    return out


def play_policy_round(
    sim: SimLink,
    predictor: PredictorLink,
    task: str,
    seed: int,
    time_limit: int,
    on_frame: Callable[[np.ndarray, dict[str, Any], dict[str, Any] | None], None] | None = None,
    label: bool = False,
    policy: Policy = ARGMAX,
    goal: bool = False,
) -> dict[str, Any]:
    """The network plays one round by `policy`; its final info. `on_frame(frame, info, prediction)` sees every
    frame with the prediction acted on (its `action` the one performed) and the last frame with None (for
    videos); with `label` every info carries the teacher's action, which is never performed (and with `goal`
    its target, `teacher_goal`)."""
    frame, info = sim.reset(task, seed, time_limit=time_limit, label=label, goal=goal)
    rng = policy.rng(seed)
    memory, taken = None, None
    while True:
        try:
            prediction = predictor.predict(frame, memory, taken)
        except ConnectionError as exc:
            raise PredictorLost(str(exc)) from None
        memory = prediction["memory"]
        action = policy.act(prediction, rng)
        taken = action if action != prediction["action"] else None  # a model whose state holds its answer is told
        if on_frame is not None:
            on_frame(frame, info, prediction if action == prediction["action"] else {**prediction, "action": action})
        frame, _, terminated, truncated, info = sim.step(action)
        if terminated or truncated:
            if on_frame is not None:
                on_frame(frame, info, None)
            return info


@dataclass
class Episode:
    """One teacher round, as recorded."""

    index: int
    seed: int
    frames: list[np.ndarray]
    actions: list[str]
    success: bool
    goals: list[tuple[float, float, float]] | None = None  # per kept frame, with `goal`: see `goal_row`
    taken: list[str] | None = None  # per kept frame with `noise` > 0: the action performed (else the label)


def goal_row(goal: dict[str, Any] | None) -> tuple[float, float, float]:
    """A data set's `goal` of a frame from its `teacher_goal` (None: the teacher searches): distance, bearing,
    frames unseen (NaN for all while it searches, for the last if the target never showed)."""
    if goal is None:
        return NO_GOAL
    unseen = goal["unseen_frames"]
    return (float(goal["distance"]), float(goal["bearing"]), float("nan") if unseen is None else float(unseen))


NOISE_ACTIONS = ("turn_left", "turn_right", "forward")


@dataclass(frozen=True)
class Recording:
    """How a teacher round is recorded (`play_teacher_round`, `record_rounds`): a random action instead of the
    teacher's with probability `noise` a frame, each such action kept for `noise_run` frames; each frame kept
    with probability `keep`; with `goal` the teacher's target beside each kept frame."""

    noise: float = 0.0
    keep: float = 1.0
    goal: bool = False
    noise_run: int = 1

    def __post_init__(self) -> None:
        if not (0 <= self.noise <= 1 and 0 < self.keep <= 1 and self.noise_run >= 1):
            raise ValueError(f"noise in [0, 1], keep in (0, 1] and noise_run >= 1, got {self}")


def play_teacher_round(
    sim: SimLink,
    task: str,
    seed: int,
    teacher: str,
    index: int,
    noise: float = 0.0,
    keep: float = 1.0,
    goal: bool = False,
    noise_run: int = 1,
) -> Episode:
    """Play one round with the teacher's actions (which come with each step, no extra round trip).

    With `noise` > 0, each step performs a random action with that probability instead of the teacher's
    (the recorded label is still the teacher's): the data then covers states just off the teacher's
    path, where a learned policy ends up when it errs (the DART remedy for covariate shift); with
    `noise_run` > 1 each random action goes on for that many frames (runs of turns: a target leaves the view
    and the teacher's labels turn back to it). With `keep` < 1 each frame is stored with that probability:
    the same number of frames then comes from more rounds (more rooms, palettes and lighting) and
    neighbouring frames are less alike.
    With `goal` each kept frame's teacher target is recorded too (`Episode.goals`).
    """
    frame, info = sim.reset(task, seed, teacher=teacher, label=True, goal=goal)
    recorder = _Recorder(index, seed, Recording(noise, keep, goal, noise_run))
    while True:
        action = recorder.act(frame, info["teacher_action"], info.get("teacher_goal"))
        frame, _, terminated, truncated, info = sim.step(action)
        if terminated or truncated:
            return recorder.episode(bool(info["success"]))


class _Recorder:
    """One episode being recorded: which frames it keeps and which actions it performs (noise), drawn from
    its own generator seeded by the round's seed, so it records the same whoever plays it."""

    def __init__(self, index: int, seed: int, how: Recording) -> None:
        self.index, self.seed, self.how = index, seed, how
        self.rng = np.random.default_rng([seed, 7919])
        self.frames: list[np.ndarray] = []
        self.actions: list[str] = []
        self.goals: list[tuple[float, float, float]] | None = [] if how.goal else None
        self.taken: list[str] | None = [] if how.noise > 0 else None
        self.run: tuple[str, int] | None = None  # the random action being repeated, and frames left of it

    def act(self, frame: np.ndarray, label: str, goal: dict[str, Any] | None = None) -> str:
        """Record (frame, label, with goals the teacher's target, with noise the action performed) if kept;
        the action to perform."""
        kept = self.how.keep >= 1 or self.rng.random() < self.how.keep  # drawn before the noise's draws
        action = self._perform(label)
        if kept:
            self.frames.append(frame.copy())
            self.actions.append(label)
            if self.goals is not None:
                self.goals.append(goal_row(goal))
            if self.taken is not None:
                self.taken.append(action)
        return action

    def _perform(self, label: str) -> str:
        """The action performed at this frame: the teacher's `label`, or with noise a random one."""
        if self.run is not None:  # a run of one random action goes on (no draws: `noise_run` 1 draws as before)
            action, left = self.run
            self.run = (action, left - 1) if left > 1 else None
            return action
        if self.how.noise > 0 and self.rng.random() < self.how.noise:
            action = NOISE_ACTIONS[int(self.rng.integers(len(NOISE_ACTIONS)))]
            self.run = (action, self.how.noise_run - 1) if self.how.noise_run > 1 else None
            return action
        return label

    def episode(self, success: bool) -> Episode:
        """The finished episode."""
        return Episode(self.index, self.seed, self.frames, self.actions, success, self.goals, self.taken)


def record_rounds(
    sim: SimVecLink,
    task: str,
    take: Callable[[], int | None],
    seed: int,
    done: Callable[[Episode], None],
    *,
    slots: int,
    teacher: str = "memory",
    noise: float = 0.0,
    keep: float = 1.0,
    goal: bool = False,
    noise_run: int = 1,
) -> None:
    """Record teacher episodes `take()` (None: no more) in `slots` lock-step rounds; `done(episode)` for each
    (as `play_teacher_round` records them)."""
    how = Recording(noise, keep, goal, noise_run)
    active: dict[int, _Recorder] = {}
    for i in range(slots):
        index = take()
        if index is None:
            break
        active[i] = _Recorder(index, seed + index, how)
    if not active:
        return
    n = len(active)

    def start_all() -> tuple[np.ndarray, list[dict[str, Any]]]:
        # each slot's frame and info (the teacher's label); a retired slot's environment is a placeholder that
        # is never stepped
        seeds = [active[i].seed if i in active else 0 for i in range(n)]
        return sim.reset_many(task, seeds, teacher=teacher, label=True, goal=goal)

    frames, current = start_all()
    retried = False
    while active:
        actions: list[str | None] = [None] * n
        for i, recorder in active.items():
            actions[i] = recorder.act(frames[i], current[i]["teacher_action"], current[i].get("teacher_goal"))
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # the episodes in flight start over (the same data)
            for i, recorder in active.items():
                active[i] = _Recorder(recorder.index, recorder.seed, how)
            frames, current = start_all()
            continue
        frames, _, terminated, truncated, infos = result
        restart: list[int] = []
        for i in list(active):
            info = infos[i]
            assert info is not None
            if not (terminated[i] or truncated[i]):
                current[i] = info
                continue
            done(active[i].episode(bool(info["success"])))
            index = take()
            if index is None:
                del active[i]
            else:
                active[i] = _Recorder(index, seed + index, how)
                restart.append(i)
        if restart:
            new, new_infos = sim.reset_many(task, [active[i].seed for i in restart], indices=restart,
                                            teacher=teacher, label=True, goal=goal)  # fmt: skip
            frames = frames.copy()
            for j, i in enumerate(restart):
                frames[i] = new[j]
                current[i] = new_infos[j]


def spread(agents: int, links: int) -> list[int]:
    """`agents` slots spread over `links` vectors as evenly as they go."""
    return [agents // links + (i < agents % links) for i in range(links)]


def in_threads(count: int, work: Callable[[int], Any]) -> list[Any]:
    """`work(i)` for i in 0..count-1, each in its own thread; their results, or the first failure raised
    once all have stopped."""
    results: list[Any] = [None] * count
    failures: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = work(i)
        except BaseException as exc:
            failures.append(exc)

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if failures:
        raise failures[0]
    return results
