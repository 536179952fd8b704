"""The research wing's analysis evaluation (`activenav-research evaluate`) with real servers: the teacher's
rounds taken from an earlier evaluation and checked, the shadow's counts against rounds played one by one, and
the teacher acting in the network's rounds in the phases asked."""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from activenav_research.shadow import TEACHER_PHASES, TeacherMismatch
from activenav_research.shadow import evaluate_with_analysis as evaluate
from activenav_research.shadow import shadow_of as of
from agent_client.evaluate import load_records
from agent_client.launcher import Stack
from agent_client.links import PredictorLink
from tests.test_agent_e2e import init_model


def test_the_teachers_rounds_can_come_from_an_earlier_evaluation_which_is_checked(tmp_path: Path) -> None:
    full, reused = tmp_path / "full.jsonl", tmp_path / "reused.jsonl"
    common = {"task": "reach_flag", "rounds": 6, "seed": 30, "agents": 2, "time_limit_fraction": 0.15,
              "progress": False}  # fmt: skip
    with Stack(str(init_model(tmp_path / "m.safetensors"))) as stack:
        played = evaluate([stack.simulator], stack.predictor, out=str(full), **common)  # type: ignore[arg-type]
        taken = evaluate([stack.simulator], stack.predictor, out=str(reused), teacher_from=str(full), **common)  # type: ignore[arg-type]
        assert taken["teacher_from"] == {"file": str(full), "replayed": 2}
        # the same rounds, the same records: the teacher's of 4 of them read from the file
        by_round = sorted((r.round, r) for r in load_records(str(reused)))
        assert [r for _, r in by_round] == sorted(load_records(str(full)), key=lambda r: r.round)
        assert {k: taken[k] for k in played if k != "frames_per_s"} == {
            k: played[k] for k in played if k != "frames_per_s"
        }

        def one_teacher_round_changed(pick: Callable[..., dict]) -> dict:
            """`full` with the teacher's frames of one round (`pick` of the rows) changed, as other.jsonl."""
            rows = [json.loads(line) for line in full.read_text().splitlines()]
            row = pick(rows, key=lambda row: row["round"])
            row["teacher_frames"] += 1
            (tmp_path / "other.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
            return row

        # the rounds past the replayed ones are the file's, not played: a changed one comes back as it is
        last = one_teacher_round_changed(max)
        evaluate([stack.simulator], stack.predictor, out=str(tmp_path / "y.jsonl"),
                 teacher_from=str(tmp_path / "other.jsonl"), **common)  # type: ignore[arg-type]  # fmt: skip
        assert (
            max(load_records(str(tmp_path / "y.jsonl")), key=lambda r: r.round).teacher_frames == last["teacher_frames"]
        )
        # a file whose teacher did not play these rounds as this one does: the replayed rounds say so
        first = one_teacher_round_changed(min)
        with pytest.raises(TeacherMismatch, match=rf"1 of the 2 rounds replayed differ; seed {first['seed']}: "):
            evaluate([stack.simulator], stack.predictor, out=str(tmp_path / "x.jsonl"),
                     teacher_from=str(tmp_path / "other.jsonl"), **common)  # type: ignore[arg-type]  # fmt: skip
        assert len(load_records(str(tmp_path / "x.jsonl"))) == 2  # what really played is kept
        (tmp_path / "junk.jsonl").write_text('{"round": 0, "seeds": 30}\n')
        with pytest.raises(ValueError, match=r"junk\.jsonl is not an evaluation's per-round file"):
            evaluate([stack.simulator], stack.predictor, teacher_from=str(tmp_path / "junk.jsonl"), **common)  # type: ignore[arg-type]
        # a seed the file lacks is refused before anything plays
        with pytest.raises(ValueError, match=r"has no teacher round of seed 36 \(1 of the 7 seeds"):
            evaluate([stack.simulator], stack.predictor, teacher_from=str(full), **{**common, "rounds": 7})  # type: ignore[arg-type]


def test_shadow_counts_the_teachers_labels_on_the_networks_own_frames(tmp_path: Path) -> None:
    """`evaluate --shadow`'s lock-step counts equal the labels of the same rounds played one by one: the
    network's rounds against the teacher's labels, the teacher's own rounds by phase, and the frame of each
    disk eaten on both sides."""
    from activenav_research.shadow import goal_key
    from agent_client.links import SimLink
    from agent_client.lockstep import play_policy_round

    def tally(counts: dict, info: dict, action: str) -> None:  # one frame, as `play_rounds` counts it
        agree = int(action == info["teacher_action"])
        counts["frames"] += 1
        counts["agree"] += agree
        counts["search_frames"] += int(info["teacher_searching"])
        counts["search_agree"] += agree * int(info["teacher_searching"])
        if "teacher_goal" in info:
            key = goal_key(info["teacher_goal"])
            counts[key] = counts.get(key, 0) + 1
            counts[key + ":agree"] = counts.get(key + ":agree", 0) + agree
        if not agree:
            phase = "searching" if info["teacher_searching"] else "heading"
            key = f"{phase}:{info['teacher_action']}>{action}"
            counts[key] = counts.get(key, 0) + 1

    def fresh() -> dict:
        return dict.fromkeys(("frames", "agree", "search_frames", "search_agree"), 0)

    model = init_model(tmp_path / "m.safetensors", network="paper_gru", seed=3)
    with Stack(str(model)) as stack:
        short = {"task": "eat_disks", "rounds": 3, "seed": 70, "agents": 2, "time_limit_fraction": 0.3,
                 "progress": False}  # 150 frames a round  # fmt: skip
        plain = evaluate([stack.simulator], stack.predictor, teacher_rounds=False, **short)
        summary = evaluate([stack.simulator], stack.predictor, shadow=True, out=str(tmp_path / "r.jsonl"), **short)
        records = {r.round: r for r in load_records(str(tmp_path / "r.jsonl"))}
        sim, pred = SimLink(stack.simulator), PredictorLink(stack.predictor)
        for r in range(3):
            counts, scored = fresh(), []

            def count(frame: np.ndarray, info: dict, prediction: dict | None, counts: dict = counts,
                      scored: list = scored) -> None:  # fmt: skip
                scored.extend([info["frames"]] * (info["score"] - len(scored)))
                if prediction is not None:
                    tally(counts, info, prediction["action"])

            play_policy_round(sim, pred, "eat_disks", 70 + r, 150, on_frame=count, label=True, goal=True)
            assert of(records[r]) == counts and counts["frames"] == 150 and of(records[r], "scored_at") == scored
            ours, ours_scored = fresh(), []  # the teacher's own round, one step at a time
            _, info = sim.reset("eat_disks", 70 + r, time_limit=150, label=True, goal=True)
            while True:
                tally(ours, info, info["teacher_action"])
                _, _, terminated, truncated, info = sim.step(info["teacher_action"])
                ours_scored.extend([info["frames"]] * (info["score"] - len(ours_scored)))
                if terminated or truncated:
                    break
            assert of(records[r], "teacher_shadow") == ours and ours["agree"] == ours["frames"] == 150
            assert of(records[r], "teacher_scored_at") == ours_scored and len(ours_scored) == records[r].teacher_score
        sim.close()
        pred.close()
    assert summary["disks_eaten"] == plain["disks_eaten"]  # the labels change nothing the network does
    sh = summary["shadow"]
    assert sh["rounds"] == 3 and sh["frames"] == 450 and 0 < sh["agreement"] < 1 and 0 < sh["search_fraction"] < 1
    total = sum(of(r)["agree"] for r in records.values())
    assert sh["agreement"] == total / 450 and "shadow" not in plain
    heading = sh["disagreements"]["heading"]
    assert abs(sum(heading.values()) - (1 - sh["agreement_heading"])) < 1e-9 and list(heading.values()) == sorted(
        heading.values(), reverse=True
    )
    by_goal = sh["by_goal"]  # every heading frame has a target on eat_disks: the rows split them all
    assert abs(sum(row["share"] for row in by_goal) - 1) < 1e-9
    assert abs(sum(row["share"] * row["agreement"] for row in by_goal) - sh["agreement_heading"]) < 1e-9
    assert any(row["view"] == "in_view" for row in by_goal) and any(row["view"] != "in_view" for row in by_goal)
    rows = {row["teacher_score_bin"]: row for row in sh["time_by_phase"]}
    assert sum(row["rounds"] for name, row in rows.items() if name != "all") == rows["all"]["rounds"] == 3
    for side, key in (("net", "shadow"), ("teacher", "teacher_shadow")):
        every = rows["all"][side]  # every frame is searching, or heading for a target in view or out of it
        assert abs(every["searching"] + every["in_view"] + every["unseen"] - 150) < 1e-9
        assert every["searching"] == sum(of(r, key)["search_frames"] for r in records.values()) / 3
    assert rows["all"]["net"]["score"] == summary["disks_eaten"]
    assert rows["all"]["teacher"]["score"] == summary["teacher_disks_eaten"] > 0
    gaps = [b - a for r in records.values() for a, b in itertools.pairwise([0, *of(r, "teacher_scored_at")])]
    assert rows["all"]["teacher"]["median_gap"] == np.median(gaps)


def test_the_teacher_can_act_in_the_networks_rounds_in_the_phases_asked(tmp_path: Path) -> None:
    """`evaluate(teacher_acts=...)`: acting in every phase, the network's rounds are the teacher's own, point
    for point; acting while it searches, exactly the searching frames are the teacher's. The model (a tracker,
    whose state carries the action taken) is told each action performed; in view, its turns and its forwards
    together are the same frames, and its turns its small and its wide ones; a turn's first frames are some; a bad
    phase or a resume with other phases is refused."""

    model = init_model(tmp_path / "t.safetensors", network="rgb_gru_track", seed=5)
    short = {"task": "eat_disks", "rounds": 3, "seed": 80, "agents": 2, "time_limit_fraction": 0.3,
             "progress": False}  # 150 frames a round  # fmt: skip
    with Stack(str(model)) as stack:
        every = evaluate([stack.simulator], stack.predictor, teacher_acts=frozenset(TEACHER_PHASES),
                         out=str(tmp_path / "every.jsonl"), **short)  # fmt: skip
        search = evaluate([stack.simulator], stack.predictor, teacher_acts=frozenset({"searching"}),
                          out=str(tmp_path / "search.jsonl"), **short)  # fmt: skip
        for name, phases in (("view", {"in_view"}), ("halves", {"in_view_turn", "in_view_forward"}),
                             ("turns", {"in_view_turn"}), ("angles", {"in_view_turn_small", "in_view_turn_wide"}),
                             ("onsets", {"in_view_turn_onset"})):  # fmt: skip
            evaluate([stack.simulator], stack.predictor, teacher_acts=frozenset(phases),
                     out=str(tmp_path / f"{name}.jsonl"), **short)  # fmt: skip
        with pytest.raises(ValueError, match="teacher acted in searching, not in_view"):
            evaluate([stack.simulator], stack.predictor, teacher_acts=frozenset({"in_view"}), resume=True,
                     out=str(tmp_path / "search.jsonl"), **short)  # fmt: skip
        with pytest.raises(ValueError, match="no teacher phase 'lost'"):
            evaluate([stack.simulator], stack.predictor, teacher_acts=frozenset({"lost"}), **short)
    assert every["shadow"]["teacher_acted"] == 1.0 and every["teacher_acts"] == ",".join(sorted(TEACHER_PHASES))

    def views(counts: dict) -> dict:  # the frames by the teacher's target, without the network's agreement
        return {k: v for k, v in counts.items() if k.startswith("goal:") and not k.endswith(":agree")}

    for r in load_records(str(tmp_path / "every.jsonl")):
        assert (r.score, r.frames, of(r, "scored_at")) == (
            r.teacher_score,
            r.teacher_frames,
            of(r, "teacher_scored_at"),
        )
        assert views(of(r)) == views(of(r, "teacher_shadow"))
        assert of(r)["search_frames"] == of(r, "teacher_shadow")["search_frames"]
    assert every["disks_eaten"] == every["teacher_disks_eaten"] > 0
    rounds = load_records(str(tmp_path / "search.jsonl"))
    assert all(of(r)["teacher_acted"] == of(r)["search_frames"] > 0 for r in rounds)
    assert all(of(r, "teacher_acts") == "searching" for r in rounds) and 0 < search["shadow"]["teacher_acted"] < 1
    # in view is its turns and its forwards: acting in both halves plays the rounds acting in view plays
    view, halves, turns = (load_records(str(tmp_path / f"{n}.jsonl")) for n in ("view", "halves", "turns"))
    assert [(r.score, of(r, "scored_at"), of(r)) for r in view] == [
        (r.score, of(r, "scored_at"), of(r)) for r in halves
    ]
    acted = [[of(r).get("teacher_acted", 0) for r in played] for played in (turns, view)]
    assert all(t <= v for t, v in zip(*acted, strict=True)) and 0 < sum(acted[0]) < sum(acted[1])
    # its turns are its small turns and its wide ones together; it acts at the first frame of some turns
    angles, onsets = (load_records(str(tmp_path / f"{n}.jsonl")) for n in ("angles", "onsets"))
    assert [(r.score, of(r, "scored_at"), of(r)) for r in turns] == [
        (r.score, of(r, "scored_at"), of(r)) for r in angles
    ]
    assert sum(of(r).get("teacher_acted", 0) for r in onsets) > 0
