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

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agent_client.links import Memory, PredictorLink, SimLink, SimVecLink
from agent_client.policy import ARGMAX, Policy
from protocol.dataset import NO_GOAL

SHADOW_COUNTS = ("frames", "agree", "search_frames", "search_agree")
GOAL_BINS_M = (2.0, 4.0, 6.0, 8.0)  # `shadow`'s distance bins of the teacher's target: 0-2, 2-4, 4-6, 6-8, 8+ m
UNSEEN_BINS = (11, 26, 51)  # and of the frames it has been out of view: 1-10, 11-25, 26-50, 51+
# the teacher's phases of a frame (`_Slot.teacher_phases`), where `play_rounds(teacher_acts=)` lets the teacher act;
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


class PredictorLost(RuntimeError):
    """The prediction server went away during the run."""


@dataclass
class _Slot:
    job: tuple[int, int]  # (round index, seed)
    phase: str = "net"  # "net", then "teacher", then the slot takes the next job
    label: str | None = None  # the teacher's action for the current frame (teacher rounds)
    previous_label: str | None = None  # and for the frame before (None at a round's first frame)
    net_info: dict[str, Any] = field(default_factory=dict)
    rng: np.random.Generator | None = None  # the policy's draws for the network's round (None: argmax)
    memory: Memory | None = None  # a recurrent model's state after the round's last frame (None: none yet)
    searching: bool = False  # the teacher knows no target for the current frame (labelled rounds)
    goal: dict[str, Any] | None = None  # the target the teacher heads for (`teacher_goal`; labelled rounds)
    shadow: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SHADOW_COUNTS, 0))  # `play_rounds`' shadow
    scored_at: list[int] = field(default_factory=list)  # the frame of each point of the round's score (`shadow`)
    taken: str | None = None  # the action performed at the last frame where it was not the model's answer

    def read_label(self, info: dict[str, Any], first: bool = False) -> None:
        """Take the teacher's label for the slot's current frame from its info (None in unlabelled rounds);
        the label it replaces becomes `previous_label` (None at a round's `first` frame)."""
        self.previous_label = None if first else self.label
        self.label, self.searching = info.get("teacher_action"), bool(info.get("teacher_searching"))
        self.goal = info.get("teacher_goal")

    def teacher_phases(self) -> tuple[str, ...]:
        """The `TEACHER_PHASES` of the current frame (labelled rounds): `searching`, or heading for a target
        `in_view` or out of view (`unseen_1-10`, …, `unseen_never`: `goal_view`), in view also whether the
        teacher's label turns (`in_view_turn`) or goes forward (`in_view_forward`), a turn's angle to the target
        (`in_view_turn_small`: under `SMALL_TURN_DEG`; `in_view_turn_wide`) and whether it starts there
        (`in_view_turn_onset`: the label at the frame before was not this turn); none without a label."""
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

    def read_score(self, info: dict[str, Any]) -> None:
        """Note the frame (`info["frames"]`) once for each point the round's score rose by in this step."""
        self.scored_at += [int(info["frames"])] * max(0, int(info["score"]) - len(self.scored_at))

    def finish(self, info: dict[str, Any]) -> dict[str, Any]:
        """The round's final `info` with its `shadow` counts and `scored_at` frames, ready for the next round
        on this slot (the teacher's, on the same seed, or a new job's)."""
        self.read_score(info)
        info = {**info, "shadow": self.shadow, "scored_at": self.scored_at}
        self.shadow, self.scored_at = dict.fromkeys(SHADOW_COUNTS, 0), []
        return info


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
    shadow: bool = False,
    teacher_acts: frozenset[str] = frozenset(),
) -> int:
    """Play jobs from `take()` (None: no more) in `slots` lock-step rounds until none is left; the network
    acts by `policy`, except in the frames of the teacher's phases `teacher_acts` (`TEACHER_PHASES`, with
    `shadow`), where the teacher's label is performed instead (`shadow`'s `teacher_acted` counts them; the
    counts of agreement are the network's own choices). A model whose state carries the action taken is
    told the one performed wherever it was not its answer (`PredictorLink.predict_batch`'s `taken`).

    For each job, `done(round, seed, net_info, teacher_info)` gets the final infos of the network's round
    and of the teacher's round on the same seed (None with `teacher_rounds=False`: only the network plays,
    for curve points whose teacher figures are known). With `shadow` the teacher labels the network's own
    frames too (it never acts there) and `net_info["shadow"]` counts them: `frames`, `agree` (the network
    took the teacher's action), the same two over the frames where the teacher was `searching`
    (`search_frames`, `search_agree`), each kind of disagreement (`heading:forward>turn_left`: the
    teacher, heading for a target, would have gone forward where the network turned left; `searching:...`),
    and the frames where the teacher heads for a target by its distance and view (`goal_key`:
    `goal:6-8:in_view`, 6 to 8 m away and in the frame; `goal:6-8:unseen_1-10`, out of view for 1 to 10
    frames; with `:agree` those where the network agreed). The teacher's own round is counted the same way in
    `teacher_info["shadow"]` (its every frame agrees: it is the teacher's time by phase that tells), and each
    info's `scored_at` lists the frame at which each point of the score came (a disk eaten).
    Returns the simulator frames played. A dropped simulator session is reconnected and the rounds in flight
    start over (a second drop before the next successful step is raised); a lost predictor raises
    `PredictorLost`.
    """
    unknown = sorted(teacher_acts - set(TEACHER_PHASES))
    if unknown or (teacher_acts and not shadow):
        raise ValueError(f"teacher_acts takes phases of {', '.join(TEACHER_PHASES)}, with shadow (the teacher's "
                         f"labels); got {', '.join(sorted(teacher_acts))}, shadow={shadow}")  # fmt: skip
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
    frames = _reset_vector(sim, task, active, n, time_limit, teacher, shadow)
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
                actions[i] = policy.act(result, slot.rng)
                slot.memory = result.get("memory")
                if shadow:
                    _tally(slot, actions[i])
                if teacher_acts and slot.label is not None and not teacher_acts.isdisjoint(slot.teacher_phases()):
                    actions[i] = slot.label
                    slot.shadow["teacher_acted"] = slot.shadow.get("teacher_acted", 0) + 1
                slot.taken = actions[i] if actions[i] != result["action"] else None
        for i, slot in active.items():
            if slot.phase == "teacher":
                actions[i] = slot.label
                if shadow:
                    _tally(slot, slot.label)
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # the rounds in flight start over
            for slot in active.values():
                slot.phase, slot.rng, slot.memory, slot.taken = "net", policy.rng(slot.job[1]), None, None
                slot.shadow, slot.scored_at = dict.fromkeys(SHADOW_COUNTS, 0), []
            frames = _reset_vector(sim, task, active, n, time_limit, teacher, shadow)
            continue
        frames, _, terminated, truncated, infos = result
        frames_played += len(active)
        restart: dict[int, _Slot] = {}
        for i, slot in list(active.items()):
            info = infos[i]
            assert info is not None
            if not (terminated[i] or truncated[i]):
                slot.read_label(info)
                if shadow:
                    slot.read_score(info)
                continue
            if shadow:
                info = slot.finish(info)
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
            for i, frame in _restart(sim, task, restart, time_limit, teacher, shadow).items():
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


def _tally(slot: _Slot, action: str) -> None:
    """Count the network's `action` against the teacher's label for the same frame (`shadow`)."""
    agree = int(action == slot.label)
    slot.shadow["frames"] += 1
    slot.shadow["agree"] += agree
    if slot.searching:
        slot.shadow["search_frames"] += 1
        slot.shadow["search_agree"] += agree
    elif slot.goal is not None:  # heading: by how far the target is and how long since the frame showed it
        key = goal_key(slot.goal)
        slot.shadow[key] = slot.shadow.get(key, 0) + 1
        slot.shadow[key + ":agree"] = slot.shadow.get(key + ":agree", 0) + agree
    if not agree:  # which disagreement: "heading:forward>turn_left" is the teacher's forward, the network's left
        key = f"{'searching' if slot.searching else 'heading'}:{slot.label}>{action}"
        slot.shadow[key] = slot.shadow.get(key, 0) + 1


def _reset_vector(
    sim: SimVecLink, task: str, active: dict[int, _Slot], n: int, time_limit: int, teacher: str, shadow: bool
) -> np.ndarray:
    """Make the session's vector of `n` environments, every active slot's network round starting (labelled
    with `shadow`); a retired slot's environment is a placeholder that is never stepped."""
    seeds = [active[i].job[1] if i in active else 0 for i in range(n)]
    frames, infos = sim.reset_many(task, seeds, teacher=teacher, time_limit=time_limit, label=shadow, goal=shadow)
    for i, slot in active.items():
        slot.read_label(infos[i], first=True)
    return frames.copy()  # decoded frames are read-only views of the reply


def _restart(sim: SimVecLink, task: str, slots: dict[int, _Slot], time_limit: int, teacher: str,
             shadow: bool) -> dict[int, Any]:  # fmt: skip
    """Start the rounds of `slots` (teacher rounds labelled, network rounds with `shadow`; with `shadow` both
    know the teacher's target), one `reset_many` per kind; the new frame of each slot."""
    out: dict[int, Any] = {}
    for phase in ("net", "teacher"):
        group = sorted(i for i, s in slots.items() if s.phase == phase)
        if not group:
            continue
        frames, infos = sim.reset_many(task, [slots[i].job[1] for i in group], indices=group, teacher=teacher,
                                       label=phase == "teacher" or shadow, goal=shadow,
                                       time_limit=time_limit)  # fmt: skip
        for j, i in enumerate(group):
            slots[i].read_label(infos[j], first=True)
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
