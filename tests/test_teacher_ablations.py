"""`simulator-server teacher-ablations`: each flaw does what it says and nothing else."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from activenav_research.teacher_ablations import STEERING, FlawedTeacher, Flaws, markdown, play_round, plot, run
from simulator_server.env import NavigationEnv

SEEDS = range(1_000_000, 1_000_004)


NEUTRAL = [("eat_disks", "forget:100000"), ("reach_correct_object", "forget:100000"), ("eat_disks", "rows:1")]


@pytest.mark.parametrize(("task", "variant"), NEUTRAL)
def test_a_flaw_at_its_neutral_setting_plays_the_teachers_own_rounds(task: str, variant: str) -> None:
    for seed in SEEDS:
        teacher, copy = play_round(task, "none", seed), play_round(task, variant, seed)
        assert (copy.score, copy.frames, copy.collisions, copy.success) == (
            teacher.score,
            teacher.frames,
            teacher.collisions,
            teacher.success,
        )


def test_a_short_memory_knows_only_targets_seen_within_its_length() -> None:
    env = NavigationEnv("eat_disks", render=False)
    env.reset(seed=1_000_002)
    k = 10
    teacher = FlawedTeacher(env.task, env.teacher.rng, forget=k, oracle=False)
    env.teacher = teacher
    seen: list[set[int]] = [{t.key for t in env.task.targets() if teacher._visible(t)}]
    forgotten = 0
    for _ in range(400):
        before = set(teacher.known)
        env.step(env.teacher_action())
        seen.append({t.key for t in env.task.targets() if teacher._visible(t)})
        alive = {t.key for t in env.task.targets()}
        assert set(teacher.known) <= set().union(*seen[-(k + 1) :])  # nothing out of view for more than k frames
        assert seen[-1] & alive <= set(teacher.known)  # and whatever is in view is known
        forgotten += len((before - set(teacher.known)) & alive)
    assert forgotten > 0  # the round did forget disks that were still on the floor


def test_an_oracle_knows_every_target_and_eats_more() -> None:
    env = NavigationEnv("eat_disks", render=False)
    env.reset(seed=1_000_001)
    teacher = FlawedTeacher(env.task, env.teacher.rng, forget=None, oracle=True)
    env.teacher = teacher
    for _ in range(200):
        env.step(env.teacher_action())
        assert set(teacher.known) == {t.key for t in env.task.targets()}
    assert sum(play_round("eat_disks", "oracle", s).score for s in SEEDS) > sum(
        play_round("eat_disks", "none", s).score for s in SEEDS
    )


def test_worse_eyes_see_fewer_disks_and_eat_fewer() -> None:
    env = NavigationEnv("eat_disks", render=False)
    env.reset(seed=1_000_003)
    sharp = FlawedTeacher(env.task, env.teacher.rng, forget=None, oracle=False)
    dim = FlawedTeacher(env.task, env.teacher.rng, forget=None, oracle=False, rows=4)
    seen = {"sharp": 0, "dim": 0}
    for _ in range(300):
        env.step(env.teacher_action())
        for name, teacher in (("sharp", sharp), ("dim", dim)):
            visible = {t.key for t in env.task.targets() if teacher._visible(t)}
            seen[name] += len(visible)
            if name == "dim":
                assert visible <= {t.key for t in env.task.targets() if sharp._visible(t)}
    assert seen["dim"] < seen["sharp"]
    assert sum(play_round("eat_disks", "rows:4", s).score for s in SEEDS) < sum(
        play_round("eat_disks", "none", s).score for s in SEEDS
    )


def test_slips_come_at_their_rate_and_are_always_another_steering_action(monkeypatch: pytest.MonkeyPatch) -> None:
    taken: list[tuple[int, int]] = []
    step = NavigationEnv.step

    def spy(self: NavigationEnv, action: int):  # records (the teacher's action, the action taken)
        taken.append((self.teacher.action(), int(action)))
        return step(self, action)

    monkeypatch.setattr(NavigationEnv, "step", spy)
    rounds = [play_round("eat_disks", "slip:0.2", s) for s in SEEDS[:2]]
    frames, slips = sum(r.frames for r in rounds), sum(r.slips for r in rounds)
    assert frames == 1000 and abs(slips / frames - 0.2) < 0.05
    differ = [(a, b) for a, b in taken if a != b]
    assert len(differ) == slips and all(b in STEERING for _, b in differ)


def test_other_search_luck_is_other_rounds_and_seeded() -> None:
    scores = {v: [play_round("eat_disks", v, s).score for s in SEEDS] for v in ("none", "search:1", "search:2")}
    assert scores["search:1"] != scores["none"] and scores["search:2"] != scores["search:1"]
    assert [play_round("eat_disks", "search:1", s).score for s in SEEDS] == scores["search:1"]  # seeded


def test_run_summarises_against_the_flawless_teacher_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "rounds.jsonl"
    first = run("eat_disks", ["forget:0"], rounds=3, first_seed=1_000_000, workers=1, out=str(out), progress=False)
    assert len(out.read_text().splitlines()) == 6
    none, forget = first["variants"]
    assert none["variant"] == "none" and none["score_ratio"] == 1.0 and none["score_ratio_ci95"] == [1.0, 1.0]
    assert forget["score"] == sum(play_round("eat_disks", "forget:0", s).score for s in range(1_000_000, 1_000_003))
    with pytest.raises(FileExistsError, match="resume"):
        run("eat_disks", ["forget:0"], rounds=3, first_seed=1_000_000, workers=1, out=str(out), progress=False)
    again = run("eat_disks", ["forget:0", "slip:0.1"], rounds=3, first_seed=1_000_000, workers=1, out=str(out),
                resume=True, progress=False)  # fmt: skip
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 9 and {r["variant"] for r in lines[6:]} == {"slip:0.1"}  # only the new variant played
    assert again["variants"][:2] == first["variants"]
    table = markdown(again)
    assert table.count("\n") == 4 and "| slip:0.1 |" in table
    shadowed = run("eat_disks", ["forget:0"], rounds=3, first_seed=1_000_000, workers=1, out=str(out), resume=True,
                   agreement=True, progress=False)  # fmt: skip
    assert len(out.read_text().splitlines()) == 15  # rounds without the count are played again, with it
    assert shadowed["variants"][0]["agreement"] == 1.0 and 0 < shadowed["variants"][1]["agreement"] < 1
    assert again["variants"][1]["agreement"] is None and "the teacher's action" in markdown(shadowed)
    plot(again, str(tmp_path / "ratios.png"))
    assert (tmp_path / "ratios.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "spec", ["slip:2", "forget:-1", "fly", "search:x", "oracle+forget:5", "none+slip:0.1", "rows:0.5"]
)
def test_a_bad_flaw_is_refused_by_name(spec: str) -> None:
    with pytest.raises(ValueError, match=r"teacher flaw|oracle cannot"):
        Flaws.parse(spec)


def test_flaws_parse_and_combine() -> None:
    assert Flaws.parse("none") == Flaws()
    assert Flaws.parse("forget:50+slip:0.05") == Flaws(slip=0.05, forget=50)
    assert Flaws.parse(" search:3 ") == Flaws(search=3)
    assert Flaws.parse("rows:2+forget:50") == Flaws(forget=50, rows=2.0)
    assert np.isclose(Flaws.parse("slip:1").slip, 1.0)


def test_agreement_counts_the_frames_that_took_the_flawless_teachers_action() -> None:
    for seed in SEEDS[:2]:
        flawless = play_round("eat_disks", "none", seed, agreement=True)
        assert flawless.agree == flawless.frames  # its own shadow, drawing the same, agrees on every frame
        slipping = play_round("eat_disks", "slip:0.1", seed, agreement=True)
        assert slipping.agree == slipping.frames - slipping.slips > 0  # every frame but its slips
        assert play_round("eat_disks", "slip:0.1", seed) == slipping.__class__(
            **{**slipping.__dict__, "agree": None, "goals": None}
        )
    lucky = [play_round("eat_disks", "search:1", s, agreement=True) for s in SEEDS]
    assert 0 < sum(r.agree for r in lucky) < sum(r.frames for r in lucky)  # other draws: other searches


def test_a_short_memory_agrees_wherever_its_target_was_seen_within_its_length() -> None:
    """The shadow's target bins line up with the memory's length: a 10-frame memory takes the flawless
    teacher's action whenever the target is in view or unseen for 1-10 frames, and not always beyond."""
    rounds = [play_round("eat_disks", "forget:10", s, agreement=True) for s in SEEDS]
    total: dict[str, int] = {}
    for r in rounds:
        assert r.goals is not None
        for key, count in r.goals.items():
            total[key] = total.get(key, 0) + count
    kept = [k for k in total if not k.endswith(":agree") and (k.endswith(":in_view") or k.endswith(":unseen_1-10"))]
    beyond = [k for k in total if not k.endswith(":agree") and k not in kept]
    assert kept and beyond and all(total[k + ":agree"] == total[k] for k in kept)
    assert sum(total.get(k + ":agree", 0) for k in beyond) < sum(total[k] for k in beyond)
    flawless = play_round("eat_disks", "none", SEEDS[0], agreement=True).goals
    assert flawless and all(flawless[k + ":agree"] == flawless[k] for k in flawless if not k.endswith(":agree"))
