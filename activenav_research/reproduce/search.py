"""`search`: active learning on the search tasks, queries answered by the memory and by the visual teacher."""

from __future__ import annotations

import itertools
import os
from typing import Any

from activenav_research.reproduce.fig8 import pooled
from activenav_research.reproduce.scales import SEARCH_TASKS, Recipe
from activenav_research.reproduce.workspace import Workspace, markdown_table, write_outputs
from agent_client.evaluate import RoundRecord, load_records
from agent_client.plots import plot_lines
from agent_client.policy import Policy
from agent_client.report import percent
from agent_client.stats import mcnemar_p, ratio_interval


def search(ws: Workspace) -> dict[str, Any]:
    """Active learning on the search tasks, queries answered by the memory and by the visual teacher; then
    the `Scale.search_long` runs, with as many labels as table2's demonstrations."""
    s = ws.scale
    rows, gains, long_rows = [], [], []
    for task in SEARCH_TASKS:
        d = ws.direct(task)
        series, bands, xs = {}, {}, {}
        runs = [(teacher, False) for teacher in ("memory", "visual")]
        runs += [(teacher, True) for t, teacher in s.search_long if t == task]
        for teacher, long in runs:
            name, budget, iterations = _search_run(ws, task, teacher, long)
            curve = ws.active(name, task, d["model"], d["train"], d["test"], strategy="entropy", teacher=teacher,
                              seed=0, budget=budget, iterations=iterations)  # fmt: skip
            if long:
                long_rows.append(_search_long(ws, task, teacher, d, name, curve))
            mine = [{"task": task, "teacher": teacher, "budget": budget, **r} for r in pooled([curve], s.curve_rounds)]
            rows += mine
            label = f"{teacher}, {budget:,} labels a step" if long else teacher
            xs[label] = [r["labels_queried"] for r in mine]
            series[label] = [r["success"] for r in mine]
            bands[label] = ([r["ci_low"] for r in mine], [r["ci_high"] for r in mine])
            gains.append(
                {
                    "task": task,
                    "teacher": teacher,
                    "budget": budget,
                    "start": mine[0]["success"],
                    "end": mine[-1]["success"],
                    "gain": mine[-1]["success"] - mine[0]["success"],
                    "labels_queried": mine[-1]["labels_queried"],
                    "end_ci": f"{percent(mine[-1]['ci_low'])}–{percent(mine[-1]['ci_high'])}",
                }
            )
        directory = os.path.join(ws.root, "search")
        os.makedirs(directory, exist_ok=True)
        plot_lines(
            os.path.join(directory, f"search-{task}.png"),
            [],
            series,
            "labels queried",
            "success rate",
            f"{task}: active learning, memory vs visual teacher\n({s.curve_rounds} rounds per point)",
            bands=bands,
            xs=xs,
        )
    shown = [
        {
            **g,
            "s": percent(g["start"]),
            "e": percent(g["end"]),
            "g": f"{100 * g['gain']:+.1f} points",
            "lq": f"{g['labels_queried']:,.0f}",
            "b": f"{g['budget']:,}",
        }
        for g in gains
    ]
    md = (
        f"# Active learning on the search tasks: memory vs visual teacher\n\nEntropy queries (β = {s.beta}) from "
        f"the table2 model, {s.search_iterations} iterations of {s.search_budget} labels with each teacher "
        f"answering; {s.curve_rounds} paired evaluation rounds per point. The paper: active learning failed with "
        "the memory teacher; it proposed a visual teacher.\n\n"
        + markdown_table(
            shown,
            {
                "task": "task",
                "teacher": "teacher answering",
                "b": "labels per iteration",
                "s": "direct imitation",
                "e": "after",
                "end_ci": "95 % CI",
                "g": "gain",
                "lq": "labels queried",
            },
        )
    )
    if long_rows:
        md += (
            f"\n## As many labels as table2's demonstrations\n\n{s.search_long_iterations} iterations of "
            f"{s.search_long_budget:,} labels; the last model plays table2's {s.eval_rounds} evaluation rounds (the "
            "network only), against table2's model and against paper_cnn trained as table2's but on more of the "
            "memory teacher's demonstrations, as many more as active learning queried labels (the two ways to "
            "spend the same labels); then both models acting by a draw from their output (`--policy sample`). "
            "Won / lost: rounds on the same seeds; p: exact McNemar.\n\n"
            + markdown_table(
                [_shown_long(r) for r in long_rows],
                {
                    "task": "task",
                    "teacher": "teacher answering",
                    "lq": "labels queried",
                    "ours": "after (95 % CI)",
                    "base": "table2's model",
                    "vs_base": "gain",
                    "more": "more demonstrations instead",
                    "vs_more": "active learning against them",
                    "drawn": "all drawn",
                    "err": "test error: ours / table2 / more",
                },
            )
        )
    write_outputs(ws, "search", rows, md, {"rows": rows, "gains": gains, "long": long_rows})
    return {"rows": rows, "gains": gains, "long": long_rows}


def _search_run(ws: Workspace, task: str, teacher: str, long: bool) -> tuple[str, int, int]:
    """A `search` run's name (its directory under the workspace), labels per iteration and iterations: the
    first runs', or with `long` the `Scale.search_long` run's (named by its labels in all)."""
    s = ws.scale
    if not long:
        return f"search/{task}-{teacher}", s.search_budget, s.search_iterations
    labels = s.search_long_budget * s.search_long_iterations
    return f"search/{task}-{teacher}-{labels}", s.search_long_budget, s.search_long_iterations


def _search_long(ws: Workspace, task: str, teacher: str, d: dict, name: str, curve: list[dict]) -> dict[str, Any]:
    """The `Scale.search_long` run `name` of `task` answered by `teacher` (its `curve`, from the direct-imitation
    steps `d`): its last model on table2's evaluation rounds (the network only), compared (`against_base`)
    with table2's model (`table2_`) and with the model trained on as many more demonstrations (`more_`), then
    acting by a draw from its output against those two drawn (`drawn_`, `more_drawn_`)."""
    s = ws.scale
    labels = s.search_long_budget * s.search_long_iterations
    if labels % s.train_frames:
        raise ValueError(f"search_long's {labels} labels are not a multiple of the {s.train_frames} training frames")
    last = curve[-1]
    final = {"path": os.path.join(name, f"model-{last['iteration']:02d}.safetensors"), "step": f"active:{name}",
             "version": last["model_version"]}  # fmt: skip
    evaluation = f"{name.replace('/', '-')}-final"
    ours = ws.evaluation(evaluation, task, final, s.eval_rounds, teacher_rounds=False)
    more = Recipe(task, frames_multiple=1 + labels // s.train_frames)
    more_train = ws.dataset(task, "train", s.train_frames * more.frames_multiple, s.keep, more.teacher)
    more_model = ws.model(more.model_name, [more_train], [d["test"]], s.epochs, more.network, more.seed)
    drawn = Policy.parse("sample")
    table_drawn, more_drawn = Recipe(task, policy="sample"), Recipe(task, frames_multiple=more.frames_multiple,
                                                                    policy="sample")  # fmt: skip
    ours_drawn = ws.evaluation(f"{evaluation}-{drawn}", task, final, s.eval_rounds, teacher_rounds=False, policy=drawn)
    pairs = {
        "table2_": (ours, ws.evaluation(f"{task}-direct", task, d["model"], s.eval_rounds)),
        "more_": (ours, ws.evaluation(more.name, task, more_model, s.eval_rounds, teacher_rounds=False)),
        "drawn_": (
            ours_drawn,
            ws.evaluation(table_drawn.name, task, d["model"], s.eval_rounds, teacher_rounds=False, policy=drawn),
        ),
        "more_drawn_": (
            ours_drawn,
            ws.evaluation(more_drawn.name, task, more_model, s.eval_rounds, teacher_rounds=False, policy=drawn),
        ),
    }
    row = {"task": task, "teacher": teacher, "labels_queried": last["labels"] - curve[0]["labels"],
           "rounds": ours["rounds"], "more_frames": more_model["samples"], "test_error": last["test_error"],
           "table2_test_error": d["model"]["test_error"], "more_test_error": more_model["test_error"],
           "model_version": last["model_version"]}  # fmt: skip
    records = {ours["step"]: load_records(ws.file(ours)), ours_drawn["step"]: load_records(ws.file(ours_drawn))}
    for prefix, (mine, theirs) in pairs.items():
        compared = against_base(mine, theirs, records[mine["step"]], load_records(ws.file(theirs)))
        row.update({prefix + key: value for key, value in compared.items()})
    return row


def _shown_long(r: dict[str, Any]) -> dict[str, Any]:
    """A `_search_long` row as its markdown table shows it."""

    def score(prefix: str) -> str:
        return f"{percent(r[prefix + 'score'])} ({percent(r[prefix + 'ci_low'])}–{percent(r[prefix + 'ci_high'])})"

    def gain(prefix: str) -> str:
        won, lost, p = r[prefix + "won"], r[prefix + "lost"], r[prefix + "p_value"]
        return f"{100 * r[prefix + 'gain']:+.1f} points (+{won} −{lost} rounds, p {p:.2g})"

    return {
        **r,
        "lq": f"{r['labels_queried']:,}",
        "ours": score("table2_"),
        "base": percent(r["table2_base_score"]),
        "vs_base": gain("table2_"),
        "more": f"{percent(r['more_base_score'])} ({r['more_frames']:,} frames)",
        "vs_more": gain("more_"),
        "drawn": f"{score('drawn_')}: {gain('drawn_')} against table2's {percent(r['drawn_base_score'])}, "
        f"{gain('more_drawn_')} against more demonstrations' {percent(r['more_drawn_base_score'])}",
        "err": f"{percent(r['test_error'])} / {percent(r['table2_test_error'])} / {percent(r['more_test_error'])}",
    }


def against_base(e: dict[str, Any], base: dict[str, Any], mine: list[RoundRecord],
                  theirs: list[RoundRecord]) -> dict[str, Any]:  # fmt: skip
    """A recipe's evaluation step `e` against its table's `base` (their rounds `mine` and `theirs`, as the
    caller read them): `score` with its 95 % interval (`ci_low`, `ci_high`), `base_score` and `gain`, and for
    a success task the rounds the recipe `won` and `lost` against the base on the same seeds with the exact
    McNemar `p_value`.

    The score is the success rate (Wilson), or for eat_disks the disks eaten as a fraction of the teacher's
    on the same seeds (the base evaluation's teacher rounds; a bootstrap over the paired rounds).
    """
    if "success_rate" in e:
        low, high = e["success_ci95"]
        won_by = {r.seed: r.success for r in mine}
        base_won = {r.seed: r.success for r in theirs}
        both = won_by.keys() & base_won.keys()
        won = sum(won_by[s] and not base_won[s] for s in both)
        lost = sum(base_won[s] and not won_by[s] for s in both)
        score, base_score, paired = e["success_rate"], base["success_rate"], (won, lost, mcnemar_p(won, lost))
    else:
        net = {r.round: r.score for r in mine}
        teacher = {r.round: r.teacher_score or 0 for r in theirs}
        rounds = sorted(net)
        if set(rounds) - set(teacher):
            raise ValueError(f"{e['step']} has rounds the teacher did not play in {base['step']}")
        pairs = [net[r] for r in rounds], [teacher[r] for r in rounds]
        total = sum(pairs[1])
        low, high = ratio_interval(*pairs)
        score = sum(pairs[0]) / total if total else 0.0
        base_score = base["disks_eaten"] / base["teacher_disks_eaten"] if base["teacher_disks_eaten"] else 0.0
        paired = (None, None, None)
    return {"score": score, "ci_low": low, "ci_high": high, "base_score": base_score, "gain": score - base_score,
            **dict(zip(("won", "lost", "p_value"), paired, strict=True))}  # fmt: skip


def by_teacher_length(mine: list[RoundRecord], theirs: list[RoundRecord], time_limit: int) -> list[dict[str, Any]]:
    """The network's successes in `mine` grouped by how long the teacher took on the same seed (its rounds in
    `theirs`): under a third of the time limit, a third to a half, a half or more, and the seeds it failed;
    each group's `rounds` and `successes` (rounds of seeds the teacher did not play are left out)."""
    cuts = [0, time_limit // 3, time_limit // 2, time_limit + 1]
    teacher = {r.seed: r.teacher_frames if r.teacher_success else None for r in theirs}
    names = ("under 1/3 of the limit", "1/3 to 1/2", "1/2 or more")
    groups = [(name, lambda f, a=a, b=b: f is not None and a <= f < b)
              for name, (a, b) in zip(names, itertools.pairwise(cuts), strict=True)]  # fmt: skip
    groups.append(("teacher failed", lambda f: f is None))
    out = []
    for name, member in groups:
        seeds = [r for r in mine if r.seed in teacher and member(teacher[r.seed])]
        out.append({"group": name, "rounds": len(seeds), "successes": sum(r.success for r in seeds)})
    return out
