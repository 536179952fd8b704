"""`activenav-research teacher-ablations`: what each kind of flaw in a copy of the teacher costs.

A network that imitates the memory teacher is a flawed copy of it. Playing the teacher itself with chosen
flaws, on the same seeds as an evaluation, prices each flaw in the evaluation's own unit — the score (disks)
or the success rate, against the flawless teacher on the same seeds:

- `search:K` — the teacher's own random choices (the spots it walks to when it searches) drawn from another
  generator (salt K): an equally good teacher with other luck. The noise floor of a paired ratio: a copy
  that makes every decision the teacher's way except where the teacher draws.
- `slip:E` — each frame, with probability E, one of the teacher's two other actions (of forward, turn left,
  turn right) instead of its own: errors spread evenly over the frames, at a rate like a test error.
- `forget:K` — a target out of view for more than K frames is forgotten (seen again, it is known again): a
  memory K frames long. `forget:0` knows only what it sees (the visual teacher, less its rule for walking
  away after a full turn in place).
- `rows:N` — a floor mark (a disk) counts as seen only once it spans N pixel rows of the frame (the
  teacher's rule: one): a teacher with worse eyes, which misses far, thin disks a network may not resolve.
- `oracle` — every target known from the first frame: what searching costs the teacher itself.

Flaws combine with `+` (`forget:50+slip:0.05`). Rounds are seeded as an evaluation's (round r plays seed
FIRST_SEED + r) and need no pixels. `--out FILE` appends each round as a JSON line as it finishes, and
`--resume` plays only the rounds that file lacks; `--png FILE` draws the ratios. `--agreement` also has the
flawless teacher shadow every round and counts the frames where the variant took its action: the figure
`activenav-research evaluate --shadow` gives for a network, calibrated on copies whose flaws are known.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm import tqdm

from simulator_server.config import FORWARD, TURN_LEFT, TURN_RIGHT
from simulator_server.env import NavigationEnv
from simulator_server.tasks import TASKS
from simulator_server.tasks.base import Target, Task
from simulator_server.teacher import Teacher

DEFAULT_VARIANTS = (
    "search:1,search:2,slip:0.02,slip:0.05,slip:0.1,slip:0.2,forget:0,forget:10,forget:25,forget:50,forget:100,"
    "forget:200,forget:50+slip:0.05,oracle"
)
STEERING = (FORWARD, TURN_LEFT, TURN_RIGHT)  # the teacher's actions (it never goes backward)


@dataclass(frozen=True)
class Flaws:
    """One variant of the teacher: `None`/0 for a flaw it does not have."""

    search: int | None = None
    slip: float = 0.0
    forget: int | None = None
    rows: float | None = None
    oracle: bool = False

    @classmethod
    def parse(cls, spec: str) -> Flaws:
        """`"none"`, or flaws joined by `+`: `search:K`, `slip:E`, `forget:K`, `rows:N`, `oracle` (a
        `ValueError` that names the bad part otherwise)."""
        if spec.strip() == "none":
            return cls()
        fields: dict[str, Any] = {}
        for part in spec.strip().split("+"):
            name, _, value = part.strip().partition(":")
            try:
                if name == "oracle" and not value:
                    fields["oracle"] = True
                elif name == "search" and int(value) >= 0:
                    fields["search"] = int(value)
                elif name == "slip" and 0.0 <= float(value) <= 1.0:
                    fields["slip"] = float(value)
                elif name == "forget" and int(value) >= 0:
                    fields["forget"] = int(value)
                elif name == "rows" and float(value) >= 1.0:
                    fields["rows"] = float(value)
                else:
                    raise ValueError
            except ValueError:
                raise ValueError(
                    f"teacher flaw {part.strip()!r} in {spec!r} is not one of search:K (K >= 0), slip:E (0 <= E "
                    "<= 1), forget:K (K >= 0 frames), rows:N (N >= 1 pixel rows), oracle, none"
                ) from None
        if fields.get("oracle") and fields.get("forget") is not None:
            raise ValueError(f"{spec!r}: an oracle cannot forget (it knows every target at every frame)")
        return cls(**fields)


class FlawedTeacher(Teacher):
    """The memory teacher with a memory of `forget` frames, eyes that need `rows` pixel rows of a floor mark,
    or an oracle's knowledge; the rest is `Teacher`'s."""

    def __init__(self, task: Task, rng: np.random.Generator, *, forget: int | None, oracle: bool,
                 rows: float | None = None) -> None:  # fmt: skip
        self.forget = forget
        self.oracle = oracle
        self.rows = 1.0 if rows is None else rows
        self.clock = 0
        self.last_seen: dict[int, int] = {}
        super().__init__(task, "memory", rng)  # its constructor observes the first frame

    def observe(self) -> None:
        """Forget what has been out of view too long (or know everything), then observe as the teacher."""
        if self.oracle:
            self.known = {t.key: t.position for t in self.task.targets()}
        elif self.forget is not None and not self.task.follows_path:
            self.clock += 1
            for target in self.task.targets():
                if self._visible(target):
                    self.last_seen[target.key] = self.clock
            self.known = {k: v for k, v in self.known.items() if self.clock - self.last_seen[k] <= self.forget}
        super().observe()

    def _visible(self, target: Target) -> bool:
        return self.world.visible(target.position, target.half_width, target.on_floor, min_rows=self.rows)


@dataclass
class AblationRound:
    """One round of one variant."""

    variant: str
    seed: int
    score: int
    success: bool
    frames: int
    collisions: int
    slips: int
    agree: int | None = None  # with `agreement`: frames whose action is the flawless teacher's for that state
    # with `agreement`: the frames where the flawless teacher heads for a target, by that target
    # (`activenav_research.shadow.goal_key`, the counts `evaluate --shadow` keeps for a network)
    goals: dict[str, int] | None = None


def play_round(task: str, variant: str, seed: int, agreement: bool = False) -> AblationRound:
    """The (flawed) memory teacher plays the round of `seed`; the world is the evaluation's round of `seed`.

    With `agreement` the flawless teacher shadows the round (it sees every frame, draws from its own copy of
    the round's generator, never acts) and `agree` counts the frames where the action taken was its action:
    `agree / frames` is what `activenav-research evaluate --shadow` reports for a network.
    """
    from activenav_research.shadow import goal_key  # the shadow's own bins

    flaws = Flaws.parse(variant)
    env = NavigationEnv(task, teacher="memory", render=False)
    env.reset(seed=seed)
    assert env.teacher is not None and env.task is not None
    shadow = Teacher(env.task, "memory", copy.deepcopy(env.teacher.rng)) if agreement else None
    agree = 0
    goals: dict[str, int] = {}
    rng = env.teacher.rng
    if flaws.search is not None:
        rng = np.random.default_rng((seed, 1, flaws.search))
    if flaws.forget is not None or flaws.oracle or flaws.rows is not None:
        env.teacher = FlawedTeacher(env.task, rng, forget=flaws.forget, oracle=flaws.oracle, rows=flaws.rows)
    env.teacher.rng = rng
    slip_rng = np.random.default_rng((seed, 2, round(flaws.slip * 1e9)))
    slips = 0
    while True:
        action = env.teacher_action()
        if flaws.slip and slip_rng.random() < flaws.slip:
            action = int(slip_rng.choice([a for a in STEERING if a != action]))
            slips += 1
        if shadow is not None:
            shadow_action, goal = shadow.plan()
            same = int(action == shadow_action)
            agree += same
            target = shadow.goal_info(goal, env.frames)
            if target is not None:
                key = goal_key(target)
                goals[key] = goals.get(key, 0) + 1
                goals[key + ":agree"] = goals.get(key + ":agree", 0) + same
        _, _, terminated, truncated, info = env.step(action)
        if shadow is not None:
            shadow.observe()
        if terminated or truncated:
            measured = shadow is not None
            return AblationRound(variant, seed, info["score"], bool(info["success"]), info["frames"],
                                 info["collisions"], slips, agree if measured else None,
                                 goals if measured else None)  # fmt: skip


def _play(job: tuple[str, str, int, bool]) -> AblationRound:
    return play_round(*job)


def run(task: str, variants: Iterable[str], *, rounds: int, first_seed: int, workers: int,
        out: str | None = None, resume: bool = False, agreement: bool = False,
        progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Play the flawless teacher (`none`) and every variant on seeds FIRST_SEED..+ROUNDS; summarise each
    against `none` on the same seeds. With `out`, rounds are appended to that JSON-lines file as they end;
    with `agreement` each round is shadowed by the flawless teacher (`play_round`; about twice the time), and
    a resumed round without those counts is played again."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; tasks are {sorted(TASKS)}")
    if rounds < 1:
        raise ValueError("rounds must be at least 1")
    names = ["none", *(v.strip() for v in variants if v.strip() and v.strip() != "none")]
    for name in names:
        Flaws.parse(name)
    done: dict[tuple[str, int], AblationRound] = {}
    if out and resume and os.path.exists(out):
        with open(out) as f:
            for line in f:
                if line.strip():
                    r = AblationRound(**json.loads(line))
                    if r.goals is not None or not agreement:
                        done[(r.variant, r.seed)] = r
    elif out and os.path.exists(out):
        raise FileExistsError(f"{out} exists: pass resume=True (--resume) to continue it, or choose another file")
    seeds = range(first_seed, first_seed + rounds)
    jobs = [(task, v, s, agreement) for v in names for s in seeds if (v, s) not in done]
    sink = open(out, "a") if out else None  # noqa: SIM115 - closed below, after the pool
    try:
        with ProcessPoolExecutor(max_workers=max(1, workers)) as pool:
            bar = tqdm(total=len(jobs), desc=f"{task} teacher ablations", unit="round", disable=not progress)
            for r in pool.map(_play, jobs, chunksize=4):
                done[(r.variant, r.seed)] = r
                if sink:
                    sink.write(json.dumps(asdict(r)) + "\n")
                    sink.flush()
                bar.update()
            bar.close()
    finally:
        if sink:
            sink.close()
    return summarise(task, names, [done[(v, s)] for v in names for s in seeds], first_seed, rounds)


def summarise(task: str, names: list[str], results: list[AblationRound], first_seed: int,
              rounds: int) -> dict[str, Any]:  # fmt: skip
    """Each variant against `none` on the same seeds: score (and success) totals, their ratio with a paired
    bootstrap interval, and how many rounds it scored more / fewer."""
    from activenav_research.shadow import by_goal, by_view  # a network's shadow split, for the copies
    from agent_client.stats import ratio_interval, wilson_interval  # the evaluations' own intervals

    by = {(r.variant, r.seed): r for r in results}
    seeds = range(first_seed, first_seed + rounds)
    base = [by[("none", s)] for s in seeds]
    has_success = TASKS[task].has_success
    rows = []
    for name in names:
        mine = [by[(name, s)] for s in seeds]
        score, base_score = [r.score for r in mine], [r.score for r in base]
        low, high = ratio_interval(score, base_score)
        wins = sum(r.success for r in mine)
        rows.append({
            "variant": name,
            "rounds": rounds,
            "score": sum(score),
            "score_per_round": sum(score) / rounds,
            "score_ratio": sum(score) / max(1, sum(base_score)),
            "score_ratio_ci95": [low, high],
            "more": sum(a > b for a, b in zip(score, base_score, strict=True)),
            "fewer": sum(a < b for a, b in zip(score, base_score, strict=True)),
            "success_rate": wins / rounds if has_success else None,  # None: a task without success
            "success_ci95": list(wilson_interval(wins, rounds)) if has_success else None,
            "slip_rate": sum(r.slips for r in mine) / max(1, sum(r.frames for r in mine)),
            # the flawless teacher's action taken, over the variant's own frames (None: not measured)
            "agreement": sum(r.agree for r in mine) / sum(r.frames for r in mine)
            if all(r.agree is not None for r in mine)
            else None,
            "collisions_per_round": sum(r.collisions for r in mine) / rounds,
            # the flawless teacher's heading frames by its target, as `evaluate --shadow` splits a network's
            "by_goal": by_goal(*_goal_counts(mine)) if all(r.goals is not None for r in mine) else None,
        })  # fmt: skip
        if rows[-1]["by_goal"] is not None:
            rows[-1]["by_view"] = by_view(rows[-1]["by_goal"])
    return {"task": task, "first_seed": first_seed, "rounds": rounds, "has_success": has_success, "variants": rows}


def _goal_counts(rounds: list[AblationRound]) -> tuple[dict[str, int], int]:
    """The rounds' `goals` counts summed, and the heading frames they cover (`by_goal`'s arguments)."""
    total: dict[str, int] = {}
    for r in rounds:
        for key, count in (r.goals or {}).items():
            total[key] = total.get(key, 0) + count
    return total, sum(count for key, count in total.items() if not key.endswith(":agree"))


def markdown(summary: dict[str, Any]) -> str:
    """The summary as a markdown table (the ratio and its interval in percent of the flawless teacher; the
    agreement column where it was measured)."""
    success = summary["has_success"]
    agreement = any(r.get("agreement") is not None for r in summary["variants"])
    head = "| variant | score a round | score / teacher's (95 % CI) | more / fewer rounds |"
    head += " success (95 % CI) |" if success else ""
    head += " the teacher's action |" if agreement else ""
    lines = [head, "|---" * (4 + success + agreement) + "|"]
    for r in summary["variants"]:
        low, high = r["score_ratio_ci95"]
        line = (f"| {r['variant']} | {r['score_per_round']:.3f} | {r['score_ratio'] * 100:.1f} % "
                f"({low * 100:.1f}–{high * 100:.1f}) | {r['more']} / {r['fewer']} |")  # fmt: skip
        if success:
            s_low, s_high = r["success_ci95"]
            line += f" {r['success_rate'] * 100:.1f} % ({s_low * 100:.1f}–{s_high * 100:.1f}) |"
        if agreement:
            line += " — |" if r.get("agreement") is None else f" {r['agreement'] * 100:.1f} % |"
        lines.append(line)
    return "\n".join(lines)


def plot(summary: dict[str, Any], path: str) -> None:
    """The variants' score ratios, with their intervals, as horizontal bars (a PNG)."""
    from agent_client.plots import plot_bars

    rows = summary["variants"]
    ratios = [r["score_ratio"] * 100 for r in rows]
    low = [r["score_ratio_ci95"][0] * 100 for r in rows]
    high = [r["score_ratio_ci95"][1] * 100 for r in rows]
    plot_bars(path, [r["variant"] for r in rows], {"score, % of the flawless teacher's": ratios},
              "% of the flawless memory teacher's score, same seeds (95 % CI)",
              f"{summary['task']}: flawed copies of the memory teacher, {summary['rounds']} rounds",
              errors={"score, % of the flawless teacher's": (low, high)})  # fmt: skip
