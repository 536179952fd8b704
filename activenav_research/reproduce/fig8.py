"""`fig8`: active learning on follow_line against the labels queried: entropy, random and DAgger at equal
budgets, and more demonstrations (the paper's Figure 8)."""

from __future__ import annotations

import os
from typing import Any

from activenav_research.reproduce.scales import DEMONSTRATIONS
from activenav_research.reproduce.workspace import StepMissing, Workspace, markdown_table, write_outputs
from agent_client.evaluate import load_records, summarise
from agent_client.plots import plot_lines
from agent_client.report import percent
from agent_client.stats import wilson_interval

STRATEGIES = ("entropy", "random", "dagger")  # the paper's Figure 8 (the strategies table has the others)


def pooled(curves: list[list[dict[str, Any]]], rounds: int) -> list[dict[str, Any]]:
    """Curves of several run seeds, point by point: mean labels and test error, success pooled over every
    seed's rounds with a Wilson interval (a model shared by several runs counted once), and the seeds'
    range."""
    rows = []
    for points in zip(*curves, strict=False):
        # the same model (every run's shared starting point) is one model's rounds, not len(points) models'
        distinct = list({p["model_version"]: p for p in points}.values())
        wins = sum(round(p["success_rate"] * rounds) for p in distinct)
        n = rounds * len(distinct)
        low, high = wilson_interval(wins, n)
        errors = [p["test_error"] for p in points if isinstance(p["test_error"], int | float)]
        rows.append(
            {
                "iteration": points[0]["iteration"],
                "labels": sum(p["labels"] for p in points) / len(points),
                "labels_queried": sum(p["labels"] - curves[0][0]["labels"] for p in points) / len(points),
                "success": wins / n,
                "ci_low": low,
                "ci_high": high,
                "success_min": min(p["success_rate"] for p in points),
                "success_max": max(p["success_rate"] for p in points),
                "test_error": sum(errors) / len(errors) if errors else "",
                "seeds": len(points),
                "query_rate": sum(p["query_rate"] or 0 for p in points) / len(points),
            }
        )
    return rows


def fig8(ws: Workspace) -> dict[str, Any]:
    """Active learning on follow_line: entropy against random and DAgger at equal label budgets."""
    s, task = ws.scale, "follow_line"
    base_data = ws.dataset(task, "train", s.fig8_base_frames, s.keep)
    full = ws.direct(task)
    base = ws.model(f"{task}-base-{s.fig8_base_frames}", [base_data], [full["test"]], s.epochs)
    start = ws.evaluation(f"{task}-base-{s.fig8_base_frames}", task, base, s.curve_rounds)  # every run's point 0
    full_eval = ws.evaluation(f"{task}-direct", task, full["model"], s.eval_rounds)
    # full-data direct imitation on the curve's seeds: the first curve_rounds rounds of table2's evaluation
    full_curve = summarise(load_records(ws.file(full_eval))[: s.curve_rounds], task, True, full_eval["time_limit"])
    rows, series, bands, xs, errors = [], {}, {}, {}, {}
    curves: dict[str, list[list[dict[str, Any]]]] = {strategy: [] for strategy in STRATEGIES}
    missing = []
    for seed in range(s.fig8_seeds):  # seed by seed: a run stopped part-way has whole comparisons so far
        for strategy in STRATEGIES:
            try:
                curves[strategy].append(ws.active(f"fig8/{strategy}-seed{seed}", task, base, base_data,
                                                  full["test"], strategy=strategy, teacher="memory", seed=seed,
                                                  budget=s.fig8_budget, iterations=s.fig8_iterations,
                                                  start=start))  # fmt: skip
            except StepMissing as exc:  # report-only: the runs finished so far
                missing.append(str(exc.args[0]))
    if not all(curves.values()):
        raise StepMissing(f"fig8 needs at least one finished run of every strategy; missing {missing}")
    try:
        curves[DEMONSTRATIONS] = [more_demonstrations(ws, task, base, start, full["test"], seed)
                                  for seed in range(s.fig8_demonstration_seeds)]  # fmt: skip
    except StepMissing as exc:
        missing.append(str(exc.args[0]))
    for strategy in curves:
        for row in pooled(curves[strategy], s.curve_rounds):
            rows.append({"strategy": strategy, **row})
        mine = [r for r in rows if r["strategy"] == strategy]
        xs[strategy] = [r["labels_queried"] for r in mine]
        series[strategy] = [r["success"] for r in mine]
        bands[strategy] = ([r["ci_low"] for r in mine], [r["ci_high"] for r in mine])
        errors[strategy] = [r["test_error"] for r in mine]
    levels = {f"direct imitation, {full['model']['samples']} frames": full_curve["success_rate"],
              "teacher": start["teacher_success_rate"]}  # fmt: skip
    shown = [
        {
            **r,
            "lq": f"{r['labels_queried']:.0f}",
            "sr": percent(r["success"]),
            "ci": f"{percent(r['ci_low'])}–{percent(r['ci_high'])}",
            "rng": f"{percent(r['success_min'])}–{percent(r['success_max'])}",
            "err": percent(r["test_error"]) if r["test_error"] != "" else "—",
            "qr": "—" if r["strategy"] == DEMONSTRATIONS else f"{r['query_rate']:.3f}",
        }
        for r in rows
    ]
    md = (
        "# Figure 8: active learning on follow_line\n\n"
        f"Starting model: paper_cnn on {base_data['samples']} teacher frames; "
        f"{s.fig8_budget} labels per iteration for every strategy, β = {s.beta}, run seeds "
        f"{ {k: len(v) for k, v in curves.items()} } of {s.fig8_seeds}, {s.curve_rounds} paired evaluation rounds "
        "per point. Full-data direct imitation "
        f"({full['model']['samples']} frames) on the same rounds: {percent(full_curve['success_rate'])}. "
        f"The paper: 40.7 % before active learning, higher after (a plot only). `{DEMONSTRATIONS}`: no active "
        "learning, paper_cnn trained from scratch as the starting model was on the memory "
        "teacher's demonstrations from the same training seeds, as many more frames as the strategies' labels "
        "(whole rounds, so a few more); its run seeds are training seeds on the same data sets.\n\n"
        + markdown_table(
            shown,
            {
                "strategy": "strategy",
                "iteration": "iteration",
                "lq": "labels queried",
                "sr": "success (pooled)",
                "ci": "95 % CI",
                "rng": "seeds' range",
                "err": "test error",
                "qr": "entropy > β rate",
            },
        )
    )
    summary = {
        "rows": rows,
        "full_data_success": full_curve["success_rate"],
        "base_frames": s.fig8_base_frames,
        "teacher_success": start["teacher_success_rate"],
        "seeds": {k: len(v) for k, v in curves.items()},
        "missing_runs": missing,
    }
    directory = write_outputs(ws, "fig8", rows, md, summary)
    plot_lines(
        os.path.join(directory, "fig8.png"),
        [],
        series,
        "labels queried",
        "success rate",
        "Figure 8: follow_line\n(run seeds "
        + ", ".join(f"{k} {len(v)}" for k, v in curves.items())
        + f";\n{s.curve_rounds} rounds a point)",
        bands=bands,
        xs=xs,
        levels=levels,
    )
    if all(isinstance(v, int | float) for ys in errors.values() for v in ys):
        plot_lines(
            os.path.join(directory, "fig8-test-error.png"),
            [],
            errors,
            "labels queried",
            "test error",
            "Figure 8: follow_line, test error",
            xs=xs,
        )
    return summary


def more_demonstrations(ws: Workspace, task: str, base: dict, start: dict, test: dict,
                         seed: int) -> list[dict[str, Any]]:  # fmt: skip
    """Figure 8's baseline that spends the labels on demonstrations instead: for each iteration, the model
    trained from scratch (training seed `seed`) on the starting set's frames plus as many more as the
    strategies queried so far, on the curve's rounds; a curve as `run_active` writes one (point 0 is the
    starting model's)."""
    s = ws.scale
    curve = [{"iteration": 0, "labels": base["samples"], "success_rate": start["success_rate"],
              "model_version": base["version"], "test_error": base["test_error"], "query_rate": ""}]  # fmt: skip
    for k in range(1, s.fig8_iterations + 1):
        frames = base["samples"] + k * s.fig8_budget  # at least this many more than the starting set's
        data = ws.dataset(task, "train", frames, s.keep)
        name = f"{task}-base-{frames}" + (f"-seed{seed}" if seed else "")
        model = ws.model(name, [data], [test], s.epochs, seed=seed)
        e = ws.evaluation(name, task, model, s.curve_rounds, teacher_rounds=False)
        point = {"labels": model["samples"], "model_version": model["version"], "test_error": model["test_error"]}
        curve.append({"iteration": k, "success_rate": e["success_rate"], "query_rate": "", **point})
    return curve
