"""Unit tests of the agent client's pieces: the entropy gate, the strategies, the interval, the curve."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_client.evaluate import RoundRecord, success_curve, summarise
from agent_client.policy import ARGMAX, Policy
from agent_client.stats import mcnemar_p, ratio_interval, wilson_interval
from agent_client.strategies import make_strategy


def test_the_agent_imports_neither_server_nor_torch_nor_ray() -> None:
    code = (
        "import sys, agent_client.cli, agent_client.collect, agent_client.evaluate, agent_client.active, "
        "agent_client.demo, agent_client.remote_env, agent_client.launcher, agent_client.gate;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'simulator_server', 'prediction_server', "
        "'ray')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_entropy_queries_strictly_above_beta_the_original_sign() -> None:
    entropy = make_strategy("entropy", np.random.default_rng(0), 0.9)
    assert entropy.query(0, {"entropy": 1.0}) and not entropy.query(0, {"entropy": 0.9})
    assert not entropy.query(0, {"entropy": 0.1})


def test_random_queries_at_entropys_running_rate() -> None:
    rule = make_strategy("random", np.random.default_rng(1), 0.9)
    # 30 % of the frames are above beta: random asks for about 30 % of them, wherever they are
    asked = sum(rule.query(0, {"entropy": 1.0 if i % 10 < 3 else 0.0}) for i in range(20_000))
    assert 0.28 < asked / 20_000 < 0.32


@pytest.mark.parametrize(("k", "n"), [(0, 10), (5, 10), (10, 10), (962, 1000), (1, 1)])
def test_wilson_interval_contains_the_rate_and_narrows(k: int, n: int) -> None:
    low, high = wilson_interval(k, n)
    assert 0 <= low <= k / n <= high <= 1
    wide = wilson_interval(k, n)
    narrow = wilson_interval(k * 10, n * 10)
    assert narrow[1] - narrow[0] < wide[1] - wide[0]


def test_wilson_interval_known_value() -> None:
    low, high = wilson_interval(962, 1000)
    assert low == pytest.approx(0.9482, abs=1e-3) and high == pytest.approx(0.9725, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_and_success_curve() -> None:
    records = [
        RoundRecord(0, 0, True, 50, 0, 1, True, 40, 0),
        RoundRecord(1, 1, True, 200, 0, 0, True, 100, 0),
        RoundRecord(2, 2, False, 400, 0, 2, True, 300, 0),
    ]
    s = summarise(records, "reach_flag", True, 400)
    assert s["success_rate"] == pytest.approx(2 / 3) and s["teacher_success_rate"] == 1.0
    assert s["mean_frames_to_success"] == 125 and s["collisions_per_round"] == 1.0
    curve = success_curve(records, 400, [0.125, 0.5, 1.0])
    assert [r["success_rate"] for r in curve] == pytest.approx([1 / 3, 2 / 3, 2 / 3])
    assert [r["teacher_success_rate"] for r in curve] == pytest.approx([1 / 3, 2 / 3, 1.0])


def test_policies_parse_print_and_refuse_what_is_not_one() -> None:
    for text in ("argmax", "sample", "sample:0.5"):
        assert str(Policy.parse(text)) == text
    assert Policy.parse("sample:1") == Policy("sample") and Policy.parse("argmax").deterministic
    for bad in ("greedy", "sample:hot", "sample:0", "sample:-1", "sample:nan", "argmax:2"):
        with pytest.raises(ValueError):
            Policy.parse(bad)


def test_argmax_acts_on_the_reply_and_sampling_draws_the_probabilities() -> None:
    reply = {"action": "forward", "probs": {"turn_left": 0.6, "turn_right": 0.1, "forward": 0.3}}
    assert ARGMAX.rng(5) is None and ARGMAX.act(reply, None) == "forward"
    sample = Policy("sample")
    rng = sample.rng(5)
    draws = [sample.act(reply, rng) for _ in range(20_000)]
    for name, p in reply["probs"].items():  # within 5 standard errors of each probability
        assert abs(draws.count(name) / len(draws) - p) < 5 * (p * (1 - p) / len(draws)) ** 0.5
    # the round's seed alone decides the draws, whatever the order of the reply's map
    shuffled = {"action": "forward", "probs": dict(reversed(list(reply["probs"].items())))}
    rng_a, rng_b = sample.rng(7), sample.rng(7)
    assert [sample.act(reply, rng_a) for _ in range(200)] == [sample.act(shuffled, rng_b) for _ in range(200)]
    rng_7, rng_8 = sample.rng(7), sample.rng(8)
    assert [sample.act(reply, rng_7) for _ in range(200)] != [sample.act(reply, rng_8) for _ in range(200)]
    # a low temperature all but picks the argmax; a high one flattens the draw
    cold, hot = Policy("sample", 0.05), Policy("sample", 100.0)
    rng_c, rng_h = cold.rng(1), hot.rng(1)
    assert {cold.act(reply, rng_c) for _ in range(500)} == {"turn_left"}
    assert abs([hot.act(reply, rng_h) for _ in range(3000)].count("turn_right") / 3000 - 1 / 3) < 0.05


def test_the_ratio_interval_brackets_the_ratio_and_narrows() -> None:
    rng = np.random.default_rng(0)
    teacher = rng.poisson(3.0, size=1000).astype(float)
    network = np.minimum(teacher, rng.poisson(2.4, size=1000))
    ratio = network.sum() / teacher.sum()
    low, high = ratio_interval(network, teacher)
    small = ratio_interval(network[:100], teacher[:100])
    assert low < ratio < high and high - low < small[1] - small[0]
    assert ratio_interval(network, teacher) == (low, high)  # seeded
    assert ratio_interval([], []) == (0.0, float("inf"))
    with pytest.raises(ValueError):
        ratio_interval([1.0, 2.0], [1.0])


def test_by_teacher_length_groups_rounds_by_the_teachers_frames_on_the_same_seed() -> None:
    from activenav_research.reproduce import by_teacher_length

    def record(
        seed: int, success: bool, teacher_frames: int | None = None, teacher_success: bool = True
    ) -> RoundRecord:
        return RoundRecord(seed, seed, success, 10, 0, 0, teacher_success, teacher_frames, 0)

    # limit 90: under 30 frames, 30-44, 45 and more; seed 4 the teacher failed
    table = [
        record(0, True, 29),
        record(1, True, 30),
        record(2, False, 44),
        record(3, True, 45),
        record(4, False, 90, False),
    ]
    network = [record(0, False), record(1, True), record(2, True), record(3, False), record(4, True), record(9, True)]
    groups = by_teacher_length(network, table, 90)
    assert [(g["rounds"], g["successes"]) for g in groups] == [(1, 0), (2, 2), (1, 0), (1, 1)]  # seed 9: no teacher
    assert [g["group"] for g in groups][-1] == "teacher failed"


def test_mcnemar_p_known_values() -> None:
    assert mcnemar_p(0, 5) == pytest.approx(2 / 32)  # five discordant rounds, all one way
    assert mcnemar_p(3, 3) == 1.0 and mcnemar_p(0, 0) == 1.0
    assert mcnemar_p(10, 30) == pytest.approx(mcnemar_p(30, 10)) and mcnemar_p(10, 30) < 0.005


def test_the_recipes_know_the_registrys_recurrent_networks() -> None:
    from activenav_research.reproduce import Recipe
    from prediction_server.networks import NETWORKS, recurrent

    # each network says itself whether it trains on rounds: no list of names kept by hand
    assert {name for name in NETWORKS if not recurrent(name)} == {"paper_cnn", "rgb_cnn", "small_cnn"}
    assert Recipe("eat_disks", network="paper_gru", keep=1.0).recurrent and not Recipe("eat_disks").recurrent
    with pytest.raises(ValueError, match="whole rounds"):
        Recipe("eat_disks", network="paper_gru")
    recipe = Recipe("eat_disks", frames_multiple=10, network="paper_gru", keep=1.0)
    assert recipe.retrains and recipe.model_name == "eat_disks-memory-x10-paper_gru-keep1"
    longer = Recipe("eat_disks", frames_multiple=10, network="paper_gru", keep=1.0, epochs_multiple=3)
    assert longer.retrains and longer.model_name == "eat_disks-memory-x10-paper_gru-keep1-epochs-x3"
    assert "3x the epochs" in longer.describe(100, 2)
    assert Recipe("reach_flag", epochs_multiple=2).retrains  # a frame network trained longer retrains too
    with pytest.raises(ValueError, match="epochs_multiple"):
        Recipe("eat_disks", epochs_multiple=0)


def test_the_shadows_target_bins_name_distance_and_frames_unseen() -> None:
    from activenav_research.shadow import goal_key

    def key(distance: float, unseen: int | None) -> str:
        return goal_key({"distance": distance, "in_view": unseen == 0, "unseen_frames": unseen})

    assert (
        key(0.0, 0) == "goal:0-2:in_view" and key(1.99, 0) == "goal:0-2:in_view" and key(2.0, 0) == "goal:2-4:in_view"
    )
    assert key(7.9, 1) == "goal:6-8:unseen_1-10" and key(8.0, 10) == "goal:8+:unseen_1-10"
    assert key(3, 11) == "goal:2-4:unseen_11-25" and key(3, 25) == "goal:2-4:unseen_11-25"
    assert key(3, 50) == "goal:2-4:unseen_26-50" and key(3, 51) == "goal:2-4:unseen_51+"
    assert key(30.0, None) == "goal:8+:unseen_never"


def test_a_frames_teacher_phases_split_its_turns_in_view_by_angle_and_onset() -> None:
    import math

    from activenav_research.shadow import TEACHER_PHASES, SlotView

    slot = SlotView()

    def phases(label: str, degrees: float = 0.0, in_view: bool = True, first: bool = False) -> tuple[str, ...]:
        goal = {"distance": 3.0, "bearing": math.radians(degrees), "in_view": in_view,
                "unseen_frames": 0 if in_view else 4}  # fmt: skip
        slot.read({"teacher_action": label, "teacher_goal": goal}, first=first)
        return slot.phases()

    assert phases("turn_left", 9.9, first=True) == ("in_view", "in_view_turn", "in_view_turn_small",
                                                    "in_view_turn_onset")  # fmt: skip
    assert phases("turn_left", 10.0) == ("in_view", "in_view_turn", "in_view_turn_wide")  # the same turn goes on
    assert phases("turn_right", -12.0) == ("in_view", "in_view_turn", "in_view_turn_wide", "in_view_turn_onset")
    assert phases("forward", 1.0) == ("in_view", "in_view_forward")
    assert phases("turn_right", -4.0) == ("in_view", "in_view_turn", "in_view_turn_small", "in_view_turn_onset")
    assert phases("turn_right", -4.0, in_view=False) == ("unseen_1-10",)  # out of view: no turn phases
    assert phases("turn_right", -3.5, first=True)[-1] == "in_view_turn_onset"  # a round's first frame starts one
    slot.read({"teacher_action": "turn_left", "teacher_searching": True})
    assert slot.phases() == ("searching",)
    assert {"in_view_turn_small", "in_view_turn_wide", "in_view_turn_onset"} <= set(TEACHER_PHASES)


def test_the_shadow_summary_splits_heading_frames_by_target() -> None:
    shadow = {"frames": 10, "agree": 6, "search_frames": 2, "search_agree": 1, "goal:2-4:in_view": 4,
              "goal:2-4:in_view:agree": 3, "goal:0-2:unseen_11-25": 1, "goal:0-2:unseen_11-25:agree": 0,
              "goal:2-4:unseen_51+": 2, "goal:2-4:unseen_51+:agree": 2, "goal:2-4:unseen_1-10": 1}  # fmt: skip
    from activenav_research.shadow import shadow_summary

    record = RoundRecord(0, 1, False, 500, 2, 0, False, 500, 3, "argmax", {"shadow": shadow})
    rows = shadow_summary([record])["by_goal"]
    assert [(r["distance_m"], r["view"]) for r in rows] == [
        ("0-2", "unseen_11-25"), ("2-4", "in_view"), ("2-4", "unseen_1-10"), ("2-4", "unseen_51+")]  # fmt: skip
    assert [r["frames"] for r in rows] == [1, 4, 1, 2] and [r["share"] for r in rows] == [1 / 8, 4 / 8, 1 / 8, 2 / 8]
    assert [r["agreement"] for r in rows] == [0.0, 0.75, 0.0, 1.0]


def test_noise_runs_repeat_one_random_action_and_keep_the_teachers_labels() -> None:
    from agent_client.lockstep import Recording, _Recorder

    frame = np.zeros((2, 2, 3), np.uint8)

    def play(how: Recording, seed: int = 5, frames: int = 400) -> tuple[list[str], list[str]]:
        recorder = _Recorder(0, seed, how)
        performed = [recorder.act(frame, "forward") for _ in range(frames)]
        return performed, recorder.actions

    single, labels = play(Recording(noise=0.2))
    assert labels == ["forward"] * 400 and 0 < sum(a != "forward" for a in single) < 400
    recorder = _Recorder(0, 5, Recording(noise=0.2))  # each frame records what was performed
    assert [recorder.act(frame, "forward") for _ in range(400)] == single == recorder.taken
    recorder = _Recorder(0, 5, Recording(noise=0.2, keep=0.5))  # the kept frames only
    performed = [recorder.act(frame, "forward") for _ in range(400)]
    assert recorder.taken is not None and 100 < len(recorder.taken) == len(recorder.actions) < 300
    rest = iter(performed)
    assert recorder.taken != recorder.actions and all(a in rest for a in recorder.taken)  # a subsequence
    assert _Recorder(0, 5, Recording()).taken is None  # without noise the labels are the actions performed
    assert play(Recording(noise=0.2, noise_run=1))[0] == single  # runs of one draw as the plain noise did
    runs, labels = play(Recording(noise=0.02, noise_run=7))
    assert labels == ["forward"] * 400
    # a random forward looks like the label; the turns come in whole runs of 7 of one action
    lengths = [len(list(group)) for action, group in itertools.groupby(runs) if action != "forward"]
    assert len(lengths) >= 2 and all(n % 7 == 0 for n in lengths)
    with pytest.raises(ValueError, match="noise_run >= 1"):
        Recording(noise_run=0)


def _rounds(scores: list[int], teacher: list[int] | None, seed: int = 0, success: list[bool] | None = None,
            ) -> list[RoundRecord]:  # fmt: skip
    won = success or [False] * len(scores)
    return [RoundRecord(round=i, seed=seed + i, success=won[i], frames=500, score=s, collisions=0,
                        teacher_success=None if teacher is None else False, teacher_frames=None,
                        teacher_score=None if teacher is None else teacher[i])
            for i, s in enumerate(scores)]  # fmt: skip


def test_compare_pairs_rounds_by_seed_in_points_of_the_teachers_score(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from agent_client.cli import main
    from agent_client.compare import compare, paired

    teacher = [3, 2, 4, 0, 3, 3, 2, 1]
    base, other = _rounds([2, 2, 3, 0, 1, 3, 2, 0], teacher), _rounds([3, 2, 4, 1, 1, 2, 2, 1], teacher)
    p = paired(base, list(reversed(other)))  # matched by seed, not by order
    assert (p["more"], p["fewer"], p["rounds"]) == (4, 1, 8)
    assert p["points_of_teacher"] == pytest.approx((16 - 13) / 18 * 100)
    assert p["score_diff_per_round"] == pytest.approx(3 / 8)
    low, high = p["points_of_teacher_ci95"]
    assert low <= p["points_of_teacher"] <= high and low < high
    same = paired(base, base)
    assert same["points_of_teacher"] == 0 and same["points_of_teacher_ci95"] == [0, 0] and same["mcnemar_p"] == 1
    # the teacher's scores may come from either file; where both hold them they must agree
    assert paired(_rounds([2, 2, 3, 0, 1, 3, 2, 0], None), other)["points_of_teacher"] == p["points_of_teacher"]
    with pytest.raises(ValueError, match="teacher's scores of base and other differ"):
        paired(base, _rounds([3, 2, 4, 1, 1, 2, 2, 1], [3] * 8))
    # success: rounds won and lost, McNemar's exact p
    wins = paired(_rounds([0] * 6, None, success=[True, False, False, False, True, False]),
                  _rounds([0] * 6, None, success=[True, True, True, True, False, False]))  # fmt: skip
    assert (wins["won"], wins["lost"]) == (3, 1) and wins["mcnemar_p"] == mcnemar_p(3, 1)
    # other seeds are refused, or with common only the shared ones count
    later = _rounds([1] * 8, teacher[4:] + [1] * 4, seed=4)
    with pytest.raises(ValueError, match="not played on the same seeds: 4 only in base"):
        paired(base, later)
    shared = compare({"a": base, "b": later}, common=True)
    assert shared["left_out"] == {"a": 4, "b": 4} and shared["rows"][1]["paired"]["rounds"] == 4
    assert shared["measure"] == "score" and shared["rows"][0]["summary"]["disks_eaten"] == 6
    with pytest.raises(ValueError, match="holds seed 0 twice"):
        paired(base + base[:1], other)
    # the command: files of per-round lines in, a line per file and the JSON summary out
    files = []
    for name, records in (("base", base), ("other", other)):
        path = tmp_path / f"{name}.jsonl"
        path.write_text("".join(json.dumps(vars(r)) + "\n" for r in records))
        files.append(str(path))
    assert main(["compare", *files, "--json", str(tmp_path / "c.json")]) == 0
    result = json.loads((tmp_path / "c.json").read_text())
    assert result["rows"][1]["paired"]["points_of_teacher"] == pytest.approx(p["points_of_teacher"])
    assert main(["compare", files[0], str(tmp_path / "missing.jsonl")]) == 1
    (tmp_path / "bad.jsonl").write_text('{"round": 0}\n')
    assert main(["compare", files[0], str(tmp_path / "bad.jsonl")]) == 1


def test_the_shipped_models_are_found_through_activenav_models(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from agent_client.demo import MODELS_ENV, shipped_model
    from agent_client.launcher import LaunchError

    (tmp_path / "eat_disks.safetensors").write_bytes(b"x")
    monkeypatch.setenv(MODELS_ENV, str(tmp_path))
    assert shipped_model("eat_disks") == str(tmp_path / "eat_disks.safetensors")
    with pytest.raises(LaunchError, match=r"holds no reach_flag\.safetensors"):
        shipped_model("reach_flag")


def test_a_per_round_file_of_before_keeps_its_analysis(tmp_path: Path) -> None:
    from agent_client.evaluate import load_records

    old = {"round": 0, "seed": 7, "success": True, "frames": 40, "score": 1, "collisions": 0, "teacher_success": True,
           "teacher_frames": 38, "teacher_score": 1, "policy": "argmax", "shadow": {"frames": 40, "agree": 30},
           "teacher_shadow": None, "scored_at": [40], "teacher_scored_at": None, "teacher_acts": None}  # fmt: skip
    plain = {**old, "shadow": None, "scored_at": None}
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(old) + "\n" + json.dumps(plain) + "\n")
    first, second = load_records(str(path))
    assert first.analysis == {"shadow": {"frames": 40, "agree": 30}, "scored_at": [40]} and second.analysis is None
    assert (first.seed, first.teacher_frames, second.success) == (7, 38, True)


def test_compare_refuses_rounds_of_another_protocol() -> None:
    from agent_client.compare import compare
    from agent_client.evaluate import protocol_of

    def rounds(limit: int) -> list[RoundRecord]:
        p = protocol_of("reach_flag", limit, "memory", {"version": 2}, True)
        return [RoundRecord(i, 100 + i, i % 2 == 0, 50, 0, 0, True, 40, 0, protocol=p) for i in range(4)]

    assert compare({"a": rounds(450), "b": rounds(450)})["rows"][1]["paired"]["rounds"] == 4
    with pytest.raises(ValueError, match="other protocols"):
        compare({"a": rounds(450), "b": rounds(90)})
    old = [RoundRecord(i, 100 + i, True, 50, 0, 0, True, 40, 0) for i in range(4)]  # files of before: no protocol
    assert compare({"a": rounds(450), "old": old})["rows"][1]["paired"]["rounds"] == 4


def test_the_modules_the_servers_import_are_set_for_one_command_only(monkeypatch: pytest.MonkeyPatch) -> None:
    from agent_client.launcher import IMPORT_ENV, imported, importing

    monkeypatch.setenv(IMPORT_ENV, "mine")
    with importing(["custom_task"]):
        assert imported() == ["--import", "mine", "--import", "custom_task"]
    assert imported() == ["--import", "mine"]
    monkeypatch.delenv(IMPORT_ENV)
    with importing(None):
        assert imported() == []
    assert IMPORT_ENV not in os.environ
