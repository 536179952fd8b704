"""`recipes`: direct imitation again where a table missed, with one change each, on the row's evaluation
rounds."""

from __future__ import annotations

import os
from dataclasses import asdict
from typing import Any

from activenav_research.reproduce.scales import PAPER, Recipe
from activenav_research.reproduce.search import against_base, by_teacher_length
from activenav_research.reproduce.workspace import StepMissing, Workspace, markdown_table, write_outputs
from agent_client.evaluate import load_records
from agent_client.plots import plot_bars
from agent_client.policy import Policy
from agent_client.report import percent
from prediction_server.networks import NETWORKS, recurrent


def _dagger(ws: Workspace, recipe: Recipe, model: dict, train: dict, test: dict) -> dict[str, Any]:
    """`recipe.dagger` DAgger iterations from the model step `model` (its data-set step `train`): the network
    plays rounds of its own, the teacher labels every frame, and the model is fine-tuned on the aggregated set
    (`Scale.recurrent_fine_tune_epochs`, `Scale.recurrent_args`). The last model, as a model step's fields."""
    s = ws.scale
    name = f"recipes/{recipe.model_name}"
    curve = ws.active(name, recipe.task, model, train, test, strategy="dagger", teacher=recipe.teacher,
                      seed=recipe.seed, budget=s.recurrent_dagger_budget, iterations=recipe.dagger,
                      epochs=s.recurrent_fine_tune_epochs, train_args=s.recurrent_args)  # fmt: skip
    last = curve[-1]
    return {"path": os.path.join(name, f"model-{last['iteration']:02d}.safetensors"), "step": f"active:{name}",
            "version": last["model_version"], "samples": last["labels"], "test_error": last["test_error"],
            "curve": curve}  # fmt: skip


def _recipe_model(ws: Workspace, recipe: Recipe, direct: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The training set and trained model of a recipe that retrains (DAgger apart); `direct` is the table's."""
    s = ws.scale
    keep = s.keep if recipe.keep is None else recipe.keep
    train = ws.dataset(recipe.task, "train", s.train_frames * recipe.frames_multiple, keep, recipe.teacher)
    epochs, init, extra = s.epochs * recipe.epochs_multiple, None, ()
    if recipe.recurrent:  # its encoder is the table's model's, or its encoder recipe's
        encoder = direct["model"] if recipe.encoder is None else _recipe_model(ws, recipe.encoder, direct)[1]
        epochs, init, extra = s.recurrent_epochs * recipe.epochs_multiple, encoder, s.recurrent_args
    model = ws.model(recipe.trained.model_name, [train], [direct["test"]], epochs, recipe.network, recipe.seed,
                     init=init, extra=extra)  # fmt: skip
    return train, model


def recipes(ws: Workspace) -> dict[str, Any]:
    """Table 2's (Table 3's) direct imitation with one or two changes per row (`Scale.recipes`), against the
    table's own row: the same epochs, test set and evaluation rounds. The visual teacher's labels follow from
    the frame alone; twice the frames come from twice the rounds; a drawing policy plays the table's model."""
    s = ws.scale
    rows, done, missing, lengths = [], [], [], []
    for recipe in s.recipes:
        task = recipe.task
        table = "table3" if task == "eat_disks" else "table2"
        try:
            d = ws.direct(task)
            base = ws.evaluation(f"{task}-direct", task, d["model"], s.eval_rounds)
            train = d["train"]
            model = d["model"]
            if recipe.retrains:
                train, model = _recipe_model(ws, recipe, d)
                if recipe.dagger:
                    model = _dagger(ws, recipe, model, train, d["test"])
            e = ws.evaluation(recipe.name, task, model, s.eval_rounds, teacher_rounds=False,
                              policy=Policy.parse(recipe.policy))  # fmt: skip
        except StepMissing:  # report-only: the rows finished so far
            missing.append(recipe.name)
            continue
        mine, theirs = load_records(ws.file(e)), load_records(ws.file(base))
        compared = against_base(e, base, mine, theirs)
        done.append(recipe)
        if "success_rate" in e:  # where its failures are, beside the table's model's (once a task)
            limit = base["time_limit"]
            if not any(row["task"] == task for row in lengths):
                lengths.append({"task": task, "model": f"{table}'s model", "time_limit": limit,
                                "groups": by_teacher_length(theirs, theirs, limit)})  # fmt: skip
            groups = by_teacher_length(mine, theirs, limit)
            described = recipe.describe(model["samples"], train["rounds"])
            lengths.append({"task": task, "model": described, "time_limit": limit, "groups": groups})
        rows.append(
            {
                **asdict(recipe),
                # the encoder recipe by its model's name, as the model's step is called (empty: the table's)
                "encoder": recipe.encoder.model_name if recipe.encoder else "",
                "table": table,
                "measure": "success" if "success_rate" in e else "disks / teacher's",
                "train_frames": model["samples"],
                "train_rounds": train["rounds"],
                **compared,
                "disks_per_round": e.get("disks_per_round"),
                "test_error": model["test_error"],
                "base_test_error": d["model"]["test_error"],
                "rounds": e["rounds"],
                "goal": PAPER[task]["goal"],
                "model_version": model["version"],
            }
        )
    if not rows:
        raise StepMissing(f"recipes has no finished row yet; missing {missing}")
    shown = [
        {
            **r,
            "recipe": recipe.describe(r["train_frames"], r["train_rounds"]),
            "ours": f"{percent(r['score'])} ({percent(r['ci_low'])}–{percent(r['ci_high'])})",
            "base": f"{percent(r['base_score'])} ({r['table']})",
            "g": f"{100 * r['gain']:+.1f} points"
            + ("" if r["won"] is None else f" (+{r['won']} −{r['lost']} rounds, p {r['p_value']:.2g})"),
            "err": f"{percent(r['test_error'])} ({r['table']} {percent(r['base_test_error'])})",
            "goal_": f"≥ {percent(r['goal'])}",
        }
        for recipe, r in zip(done, rows, strict=True)
    ]
    md = (
        "# Recipes: direct imitation with one change\n\n"
        f"{s.epochs} epochs from scratch, the table row's test set (the memory teacher's labels) and its "
        f"{s.eval_rounds} evaluation rounds; each row changes table2's (table3's) paper_cnn on 1x the memory "
        "teacher's frames, training seed 0, argmax policy: the teacher, the number of frames, the network, the "
        "seed, or the policy (a row that changes only the policy plays the table's own model). A recurrent "
        f"network ({', '.join(n for n in NETWORKS if recurrent(n))}; paper_gru_nomemory has no memory, a control) "
        "keeps every frame of its "
        "rounds and takes the table's model as its encoder (or the row's named encoder recipe's model), frozen; "
        f"its memory and outputs train {s.recurrent_epochs} epochs "
        f"({' '.join(s.recurrent_args)}; rounds a step), its test error is per frame over whole test rounds. "
        "The measure is "
        "success, or for eat_disks the disks eaten as a fraction of the memory teacher's on the same seeds "
        "(its interval a bootstrap over the paired rounds). A success row's gain names the rounds it won and lost "
        "against the table's on the same seeds, with the exact McNemar p-value of that split.\n\n"
        + markdown_table(
            shown,
            {
                "task": "task",
                "recipe": "training set and policy",
                "measure": "measure",
                "ours": "ours (95 % CI)",
                "base": "the table's",
                "g": "gain",
                "err": "test error",
                "goal_": "goal",
            },
        )
        + (f"\nNot run yet: {', '.join(missing)}.\n" if missing else "")
    )
    if lengths:
        lengths.sort(key=lambda r: r["task"])  # stable: each task's rows in the recipes' order, its table's first
        cells = [
            {"task": r["task"], "model": r["model"], "limit": r["time_limit"]}
            | {g["group"]: f"{g['successes']} / {g['rounds']}" for g in r["groups"]}
            for r in lengths
        ]
        columns = {"task": "task", "model": "model and policy", "limit": "time limit"}
        for i, group in enumerate(g["group"] for g in lengths[0]["groups"]):  # groups no task has rounds in go
            if any(r["groups"][i]["rounds"] for r in lengths):
                columns[group] = f"teacher: {group}"
        md += (
            "\n## Where the failures are\n\nSuccesses / rounds, the rounds grouped by how many frames the memory "
            "teacher took on the same seed (from the table's evaluation): a network that sees one frame cannot "
            "know where it has already looked, and the teacher's long rounds are its long searches.\n\n"
            + markdown_table(cells, columns)
        )
    directory = write_outputs(ws, "recipes", rows, md, {"rows": rows, "missing": missing, "by_teacher_length": lengths})

    def label(r: dict[str, Any]) -> str:
        encoder = f" on {r['encoder'].removeprefix(r['task'] + '-')}" if r["encoder"] else ""
        dagger = f", DAgger {r['dagger']}" if r["dagger"] else ""
        return (f"{r['task']}: {r['network']}{encoder}, {r['teacher']}, {r['frames_multiple']}x, seed {r['seed']}, "
                f"{r['policy']}{dagger}")  # fmt: skip

    labels = [label(r) for r in rows]
    plot_bars(
        os.path.join(directory, "recipes.png"),
        labels,
        {"recipe": [r["score"] for r in rows], "table2 / table3": [r["base_score"] for r in rows]},
        "success rate (eat_disks: disks / teacher's)",
        f"Recipes against the tables' rows ({s.eval_rounds} rounds each)",
        errors={"recipe": ([r["ci_low"] for r in rows], [r["ci_high"] for r in rows])},
    )
    return {"rows": rows}
