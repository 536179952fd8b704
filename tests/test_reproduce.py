"""`activenav-research reproduce ... --scale quick`: every experiment end to end with real servers, outputs checked
for shape and sanity (columns, real numbers, intervals around their rates, curves monotone where they must
be, equal label budgets) — not for the headline values, which need the paper scale.

The experiments share one workspace, as they do for a user (fig8 and fig9 reuse table2's models and rounds),
so the module's tests run in order; each also runs alone (it then makes what it needs).
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from activenav_research.cli import main
from activenav_research.reproduce import SCALES, Workspace, export_workspace
from agent_client.seeds import ACTIVE, TABLE, active_seed

# a quick experiment starts servers and several training processes: `search` takes 146 s on a quiet 2-core AVX2
# EPYC (each training process spends ~7 s importing torch and its optimizer's dynamo before its first step) and
# timed out at 240 s there while other work shared the cores
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("reproduce")


def run(workspace: Path, experiment: str, capsys: pytest.CaptureFixture) -> dict:
    code = main(["reproduce", experiment, "--scale", "quick", "--out", str(workspace), "--resume"])
    captured = capsys.readouterr()
    assert code == 0, captured.err.strip().splitlines()[-3:]
    out = captured.out
    return json.loads(out.strip().splitlines()[-1])


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def rate(value: str) -> float:
    x = float(value)
    assert math.isfinite(x) and 0.0 <= x <= 1.0, value
    return x


def check_outputs(workspace: Path, experiment: str, pngs: list[str]) -> dict:
    directory = workspace / experiment
    for name in [f"{experiment}.csv", f"{experiment}.md", *pngs]:
        assert (directory / name).stat().st_size > 100, name
    summary = json.loads((directory / "summary.json").read_text())
    assert summary["experiment"] == experiment and summary["scale"] == "quick" and summary["wall_s"] > 0
    assert "Wall time" in (directory / f"{experiment}.md").read_text()
    return summary


def test_seed_ranges_are_disjoint_and_bounded() -> None:
    spans = sorted((r.start, r.stop) for r in TABLE)
    assert all(a[1] <= b[0] for a, b in itertools.pairwise(spans))
    seeds = {active_seed(s, i, e) for s in (0, 99) for i in (0, 99) for e in (0, 9_999)}
    assert len(seeds) == 8 and all(ACTIVE.start <= x < ACTIVE.stop for x in seeds)
    for bad in ((100, 0, 0), (0, 100, 0), (0, 0, 10_000), (-1, 0, 0)):
        with pytest.raises(ValueError):
            active_seed(*bad)


def test_table2(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    result = run(workspace, "table2", capsys)
    assert result["table2"]["wall_s"] > 0
    check_outputs(workspace, "table2", ["table2.png"])
    table = rows(workspace / "table2" / "table2.csv")
    assert [r["task"] for r in table] == ["reach_flag", "reach_correct_object", "follow_line"]
    for r in table:
        assert rate(r["ci_low"]) <= rate(r["success"]) <= rate(r["ci_high"])
        rate(r["teacher_success"])
        rate(r["test_error"])
        assert int(r["rounds"]) == 4 and int(r["train_frames"]) >= 240
    md = (workspace / "table2" / "table2.md").read_text()
    assert "| reach_correct_object |" in md and "53.1 %" in md  # the paper's figure beside ours


def test_table2s_evaluations_on_a_ray_cluster_give_the_same_table(workspace: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture) -> None:  # fmt: skip
    pytest.importorskip("ray")
    copy = tmp_path / "on-ray"
    shutil.copytree(workspace, copy)
    state = json.loads((copy / "steps.json").read_text())
    evaluations = [name for name in state["steps"] if name.startswith("eval:")]
    assert evaluations
    for name in evaluations:  # made again, their agents as Ray tasks against the servers as actors
        del state["steps"][name]
    (copy / "steps.json").write_text(json.dumps(state))
    shutil.rmtree(copy / "evals")
    code = main(["reproduce", "table2", "--scale", "quick", "--out", str(copy), "--resume", "--ray", "local"])
    assert code == 0, capsys.readouterr().err.strip().splitlines()[-3:]
    remade = json.loads((copy / "steps.json").read_text())["steps"]
    assert all(name in remade for name in evaluations)
    assert rows(copy / "table2" / "table2.csv") == rows(workspace / "table2" / "table2.csv")


def test_a_rerun_resumes_and_a_fresh_run_refuses_to_mix(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    steps = (workspace / "steps.json").read_text()
    result = run(workspace, "table2", capsys)
    assert (workspace / "steps.json").read_text() == steps  # nothing was made again
    assert result["table2"]["this_run_s"] < result["table2"]["wall_s"]
    assert main(["reproduce", "table2", "--scale", "quick", "--out", str(workspace)]) == 1
    assert "--resume" in capsys.readouterr().err
    assert main(["reproduce", "table2", "--scale", "paper", "--out", str(workspace), "--resume"]) == 1
    assert "another scale" in capsys.readouterr().err
    # --report makes nothing: fig8's steps are not there yet
    assert main(["reproduce", "fig8", "--scale", "quick", "--out", str(workspace), "--report"]) == 1
    assert "data:follow_line-memory-train-120" in capsys.readouterr().err
    assert (workspace / "steps.json").read_text() == steps


def test_table3(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    run(workspace, "table3", capsys)
    check_outputs(workspace, "table3", ["table3.png"])
    (row,) = rows(workspace / "table3" / "table3.csv")
    assert int(row["disks"]) >= 0 and int(row["teacher_disks"]) > 0 and int(row["rounds"]) == 4
    assert float(row["ratio"]) == pytest.approx(int(row["disks"]) / int(row["teacher_disks"]))


def test_fig9_is_read_off_table2s_rounds(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    run(workspace, "fig9", capsys)
    check_outputs(workspace, "fig9", ["fig9.png"])
    curve = rows(workspace / "fig9" / "fig9.csv")
    fractions = [float(r["fraction"]) for r in curve]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    for key in ("success_rate", "teacher_success_rate"):
        values = [rate(r[key]) for r in curve]
        assert values == sorted(values)  # a longer limit never loses a round
    table = {r["task"]: r for r in rows(workspace / "table2" / "table2.csv")}
    assert float(curve[-1]["success_rate"]) == float(table["reach_flag"]["success"])


def test_an_exported_workspace_resumes_without_its_data_and_models(
    workspace: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    copy = tmp_path / "exported"
    code = main(["reproduce", "fig9", "--scale", "quick", "--out", str(workspace), "--resume", "--export", str(copy)])
    assert code == 0
    capsys.readouterr()
    assert (copy / "steps.json").exists() and (copy / "evals" / "reach_flag-direct.jsonl").exists()
    assert not (copy / "data").exists() and not list(copy.rglob("*.safetensors"))
    steps = (copy / "steps.json").read_text()
    run(copy, "fig9", capsys)  # read off the exported rounds: no data set or model is needed, none re-made
    assert (copy / "steps.json").read_text() == steps
    assert (copy / "fig9" / "fig9.csv").read_text() == (workspace / "fig9" / "fig9.csv").read_text()


def test_fig8_equal_budgets(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    run(workspace, "fig8", capsys)
    summary = check_outputs(workspace, "fig8", ["fig8.png", "fig8-test-error.png"])
    curve = rows(workspace / "fig8" / "fig8.csv")
    by_strategy: dict[str, list[dict[str, str]]] = {}
    for r in curve:
        by_strategy.setdefault(r["strategy"], []).append(r)
    assert sorted(by_strategy) == ["dagger", "demonstrations", "entropy", "random"]
    for strategy, points in by_strategy.items():
        labels = [float(p["labels_queried"]) for p in points]
        if strategy == "demonstrations":  # whole rounds of demonstrations: at least as many frames as labels
            assert labels[0] == 0.0 and 30.0 <= labels[1] <= labels[2] and labels[2] >= 60.0
        else:  # every strategy queried exactly the budget each iteration: 0, 30, 60 labels
            assert labels == [0.0, 30.0, 60.0]
        for p in points:
            assert rate(p["ci_low"]) <= rate(p["success"]) <= rate(p["ci_high"])
            rate(p["test_error"])
    starts = {points[0]["success"] for points in by_strategy.values()}
    assert len(starts) == 1  # one starting model on the same paired seeds
    rate(str(summary["full_data_success"]))
    csv_text = (workspace / "fig8" / "fig8.csv").read_text()
    assert main(["reproduce", "fig8", "--scale", "quick", "--out", str(workspace), "--report"]) == 0
    assert (workspace / "fig8" / "fig8.csv").read_text() == csv_text  # the same outputs from the cached runs


def test_strategies_against_more_demonstrations(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    """The whole table at the quick scale: every arm beside more demonstrations on both measures, equal labels,
    intervals around their scores, paired differences where the design makes them, the same outputs again
    from the cached runs."""
    run(workspace, "strategies", capsys)
    st = SCALES["quick"].strategies
    tasks = [t for t, _ in st.tasks]
    summary = check_outputs(workspace, "strategies", [f"{t}{s}.png" for t in tasks for s in ("", "-interventions")])
    table = rows(workspace / "strategies" / "strategies.csv")
    assert {(r["task"], r["strategy"]) for r in table} == {(t, s) for t in tasks
                                                          for s in (*st.strategies, "demonstrations")}  # fmt: skip
    for r in table:
        budget = st.budget * int(r["iteration"])  # every arm's labels: demonstrations exactly, a strategy at most
        # (it stops at 20 frames visited per label: a network too sure of itself asks for fewer)
        assert float(r["queried"]) == budget if r["strategy"] == "demonstrations" else float(r["queried"]) <= budget
        assert float(r["ci_low"]) <= float(r["score"]) <= float(r["ci_high"])
        if r["task"] != "eat_disks":
            rate(r["score"])
        paired = int(r["iteration"]) > 0 and r["strategy"] != "demonstrations"
        assert bool(r.get("p")) == paired
        if paired:
            assert float(r["diff_low"]) <= float(r["difference"]) <= float(r["diff_high"]) and rate(r["p"])
            assert int(r["pairs"]) == st.seeds * st.curve_rounds
    starts = {(r["task"], r["score"]) for r in table if r["iteration"] == "0"}
    assert len(starts) == len(tasks)  # one starting model per task, on the same paired rounds
    for task in tasks:  # each threshold set where the starting model's frames are queried at one rate
        calibration = summary["starts"][task]["calibration"]
        assert calibration["frames"] >= st.calibration_frames and set(calibration["params"]) >= {"bald", "margin"}
    text = (workspace / "strategies" / "strategies.md").read_text()
    assert main(["reproduce", "strategies", "--scale", "quick", "--out", str(workspace), "--report"]) == 0
    assert (workspace / "strategies" / "strategies.md").read_text() == text  # the same from the cached runs


def test_a_model_missing_from_an_export_is_retrained_the_same(workspace: Path, tmp_path: Path) -> None:
    copy = tmp_path / "exported"
    export_workspace(str(workspace), str(copy))
    with Workspace(str(copy), SCALES["quick"], resume=True, progress=False) as ws:
        data = ws.dataset("follow_line", "train", 120, 0.5)
        test = ws.dataset("follow_line", "test", 120)
        base = ws.model("follow_line-base-120", [data], [test], 1)
        assert not Path(copy, base["path"]).exists()
        made = Path(ws.file(base))  # the data sets, then the model, re-made from their seeds: accepted
    assert made.exists()
    steps = json.loads((copy / "steps.json").read_text())["steps"]
    assert steps["model:follow_line-base-120"]["result"]["test_error"] == base["test_error"]
    assert "remade_s" in steps["model:follow_line-base-120"]


def test_search_memory_against_visual(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    run(workspace, "search", capsys)
    summary = check_outputs(workspace, "search", ["search-reach_flag.png", "search-reach_correct_object.png"])
    gains = summary["gains"]
    assert [(g["task"], g["teacher"], g["budget"]) for g in gains] == [
        ("reach_flag", "memory", 30), ("reach_flag", "visual", 30),
        ("reach_correct_object", "memory", 30), ("reach_correct_object", "visual", 30),
        ("reach_correct_object", "visual", 240),
    ]  # fmt: skip
    for task in ("reach_flag", "reach_correct_object"):
        memory, visual, *long = (g for g in gains if g["task"] == task)
        assert memory["start"] == visual["start"]  # the same direct-imitation model on the same seeds
        assert memory["labels_queried"] == visual["labels_queried"] == 30
        for g in (memory, visual, *long):
            assert g["gain"] == pytest.approx(g["end"] - g["start"])
    # as many labels as table2's demonstrations: the last model on table2's rounds, against table2's model, against
    # a model trained on that many more demonstrations, and drawn against table2's drawn; round by round
    (long,) = summary["long"]
    assert long["labels_queried"] == 240 and long["rounds"] == 4 and long["more_frames"] >= 480
    steps = json.loads((workspace / "steps.json").read_text())["steps"]
    assert long["table2_base_score"] == steps["eval:reach_correct_object-direct"]["result"]["success_rate"]
    assert "eval:reach_correct_object-memory-x2" in steps and "eval:reach_correct_object-direct-sample" in steps
    assert steps["eval:search-reach_correct_object-visual-240-final-sample"]["settings"]["policy"] == "sample"
    for prefix in ("table2_", "more_", "drawn_", "more_drawn_"):
        assert rate(long[prefix + "ci_low"]) <= rate(long[prefix + "score"]) <= rate(long[prefix + "ci_high"])
        assert long[prefix + "gain"] == pytest.approx(long[prefix + "score"] - rate(long[prefix + "base_score"]))
        assert 0 <= long[prefix + "won"] + long[prefix + "lost"] <= 4 and 0 < long[prefix + "p_value"] <= 1
    assert long["table2_score"] == long["more_score"] and long["drawn_score"] == long["more_drawn_score"]
    assert "As many labels as table2's demonstrations" in (workspace / "search" / "search.md").read_text()


def test_recipes_against_table2s_rows(workspace: Path, capsys: pytest.CaptureFixture) -> None:
    run(workspace, "recipes", capsys)
    summary = check_outputs(workspace, "recipes", ["recipes.png"])
    retrained, drawn, memory, on_encoder = rows(workspace / "recipes" / "recipes.csv")
    recipe = [retrained[k] for k in ("task", "teacher", "frames_multiple", "network", "seed", "policy")]
    assert recipe == ["reach_correct_object", "visual", "1", "rgb_cnn", "1", "sample"]
    table = {r["task"]: r for r in rows(workspace / "table2" / "table2.csv")}
    assert float(retrained["base_score"]) == float(table["reach_correct_object"]["success"])  # the same rounds
    for row in (retrained, drawn):
        assert float(row["gain"]) == pytest.approx(float(row["score"]) - float(row["base_score"]))
        assert rate(row["ci_low"]) <= rate(row["score"]) <= rate(row["ci_high"]) and int(row["rounds"]) == 4
    assert int(retrained["train_frames"]) >= 240
    # where the failures are: table2's model, then the success row, each round in one group of the teacher's length
    table_model, mine = summary["by_teacher_length"][:2]  # reach_correct_object's (then reach_flag's)
    assert table_model["model"] == "table2's model" and mine["model"].startswith("rgb_cnn, visual teacher")
    for r, score in ((table_model, retrained["base_score"]), (mine, retrained["score"])):
        assert sum(g["rounds"] for g in r["groups"]) == 4 and r["time_limit"] > 0
        assert sum(g["successes"] for g in r["groups"]) == round(4 * float(score))
    won, lost = int(retrained["won"]), int(retrained["lost"])  # paired with table2's rounds, seed by seed
    assert float(retrained["gain"]) == pytest.approx((won - lost) / 4) and 0 < float(retrained["p_value"]) <= 1
    assert drawn["won"] == drawn["lost"] == drawn["p_value"] == ""  # eat_disks has no success to pair
    assert retrained["model_version"] != table["reach_correct_object"]["model_version"]
    steps = json.loads((workspace / "steps.json").read_text())["steps"]
    assert "data:reach_correct_object-visual-train-240-keep0.5" in steps  # the visual teacher drove it
    assert steps["model:reach_correct_object-visual-x1-rgb_cnn-seed1"]["settings"] == {
        "epochs": 1,
        "network": "rgb_cnn",
        "seed": 1,
    }
    # eat_disks with a drawing policy plays table3's own model, scored against table3's teacher rounds
    (table3,) = rows(workspace / "table3" / "table3.csv")
    assert drawn["task"] == "eat_disks" and drawn["measure"] == "disks / teacher's" and drawn["policy"] == "sample"
    assert drawn["model_version"] == table3["model_version"] and "model:eat_disks-direct-sample" not in steps
    assert steps["eval:eat_disks-direct-sample"]["settings"] == {"rounds": 4, "teacher_rounds": False,
                                                                 "policy": "sample"}  # fmt: skip
    drawn_rounds = [json.loads(line) for line in (workspace / "evals" / "eat_disks-direct-sample.jsonl").open()]
    assert {r["policy"] for r in drawn_rounds} == {"sample"} and len(drawn_rounds) == 4
    disks = sum(r["score"] for r in drawn_rounds)
    assert float(drawn["score"]) == pytest.approx(disks / int(table3["teacher_disks"]))
    assert float(drawn["base_score"]) == pytest.approx(float(table3["ratio"]))
    assert "recipes" in (workspace / "report.html").read_text()
    # a memory: paper_gru on every frame of whole rounds, its encoder table2's model's
    assert (memory["task"], memory["network"], memory["keep"]) == ("reach_flag", "paper_gru", "1.0")
    gru_model = steps["model:reach_flag-memory-x2-paper_gru-keep1"]
    assert gru_model["settings"] == {
        "epochs": 2,
        "network": "paper_gru",
        "seed": 0,
        "init": table["reach_flag"]["model_version"],
        "extra": ["--batch-size", "4"],
    }
    assert "data:reach_flag-memory-train-480" in steps and int(memory["train_frames"]) >= 480
    assert rate(memory["ci_low"]) <= rate(memory["score"]) <= rate(memory["ci_high"])
    from prediction_server.modelfile import load_model

    _, spec, _ = load_model(workspace / "models" / "reach_flag-memory-x2-paper_gru-keep1.safetensors")
    assert spec.network == "paper_gru" and spec.training["init"]["taken"] == "encoder"
    # then DAgger from it: its own rounds, every frame labelled in order, and the fine-tuned model is the row's
    run_dir = workspace / "recipes" / "reach_flag-memory-x2-paper_gru-keep1-dagger1"
    curve = steps["active:recipes/reach_flag-memory-x2-paper_gru-keep1-dagger1"]["result"]["curve"]
    assert [p["iteration"] for p in curve] == [0, 1] and curve[1]["queried"] == 120
    assert memory["model_version"] == curve[1]["model_version"] != gru_model["result"]["version"]
    from protocol.dataset import load_dataset

    queried, _ = load_dataset(run_dir / "active-01")
    for episode in np.unique(queried.episode):  # whole rounds from their first frame (the last one cut)
        assert sorted(queried.step[queried.episode == episode]) == list(range((queried.episode == episode).sum()))
    assert queried.taken is not None and (queried.taken != queried.actions).any()  # the network drove, not the teacher
    _, tuned, _ = load_model(run_dir / "model-01.safetensors")
    assert tuned.network == "paper_gru" and tuned.training["init"]["taken"] == "all"
    # rgb_gru on the encoder of the first row's model (an rgb_cnn), not table2's
    assert (on_encoder["task"], on_encoder["network"]) == ("reach_correct_object", "rgb_gru")
    name = "reach_correct_object-memory-x1-rgb_gru-keep1-on-visual-x1-rgb_cnn-seed1"
    assert steps[f"model:{name}"]["settings"]["init"] == retrained["model_version"]
    _, spec, _ = load_model(workspace / "models" / f"{name}.safetensors")
    assert spec.network == "rgb_gru" and spec.training["init"]["taken"] == "encoder"


def test_recipes_report_only_needs_a_finished_row(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["reproduce", "recipes", "--scale", "quick", "--out", str(tmp_path / "empty"), "--report"]) == 1
    assert "recipes has no finished row yet" in capsys.readouterr().err
    assert not (tmp_path / "empty" / "recipes").exists()


@pytest.mark.parametrize("experiment", ["table2", "table3", "strategies"])
def test_the_committed_paper_workspace_gives_its_committed_figures(experiment: str, tmp_path: Path) -> None:
    # the paper-scale tables, re-read from the committed workspace (nothing re-made): the same markdown
    import shutil

    committed = Path(__file__).resolve().parents[1] / "results" / "reproduce-paper"
    copy = tmp_path / "ws"
    shutil.copytree(committed, copy)
    assert main(["reproduce", experiment, "--scale", "paper", "--out", str(copy), "--resume", "--report"]) == 0
    made = (copy / experiment / f"{experiment}.md").read_text()
    assert made == (committed / experiment / f"{experiment}.md").read_text()
