"""`table2`: direct imitation on reach_flag, reach_correct_object and follow_line (the paper's Table 2)."""

from __future__ import annotations

import os
from typing import Any

from activenav_research.reproduce.scales import PAPER, TABLE2_TASKS
from activenav_research.reproduce.workspace import Workspace, markdown_table, write_outputs
from agent_client.plots import plot_bars
from agent_client.report import percent


def table2(ws: Workspace) -> dict[str, Any]:
    """Direct imitation on the three success tasks."""
    rows = []
    for task in TABLE2_TASKS:
        d = ws.direct(task)
        e = ws.evaluation(f"{task}-direct", task, d["model"], ws.scale.eval_rounds)
        paper = PAPER[task]
        rows.append(
            {
                "task": task,
                "success": e["success_rate"],
                "ci_low": e["success_ci95"][0],
                "ci_high": e["success_ci95"][1],
                "teacher_success": e["teacher_success_rate"],
                "test_error": d["model"]["test_error"],
                "rounds": e["rounds"],
                "train_frames": d["model"]["samples"],
                "mean_frames_to_success": e["mean_frames_to_success"],
                "collisions_per_round": e["collisions_per_round"],
                "paper_success": paper["success"],
                "paper_teacher": paper["teacher"],
                "paper_test_error": paper["test_error"],
                "goal": paper["goal"],
                "model_version": d["model"]["version"],
            }
        )
    shown = [
        {
            **r,
            "ours": f"{percent(r['success'])} ({percent(r['ci_low'])}–{percent(r['ci_high'])})",
            "teacher": percent(r["teacher_success"]),
            "paper": percent(r["paper_success"])
            + (f" (teacher {percent(r['paper_teacher'])})" if r["paper_teacher"] else ""),
            "err": percent(r["test_error"]),
            "perr": percent(r["paper_test_error"]),
            "g": f"≥ {percent(r['goal'])}",
        }
        for r in rows
    ]
    md = "# Table 2: direct imitation\n\n" + markdown_table(
        shown,
        {
            "task": "task",
            "ours": "success, ours (95 % CI)",
            "teacher": "teacher, same seeds",
            "paper": "the paper",
            "err": "test error, ours",
            "perr": "the paper's",
            "g": "goal",
            "rounds": "rounds",
            "train_frames": "frames",
        },
    )
    directory = write_outputs(ws, "table2", rows, md, {"rows": rows})
    plot_bars(
        os.path.join(directory, "table2.png"),
        list(TABLE2_TASKS),
        {
            "ours": [r["success"] for r in rows],
            "teacher (same seeds)": [r["teacher_success"] for r in rows],
            "the paper": [r["paper_success"] for r in rows],
        },
        "success rate",
        f"Table 2: direct imitation ({ws.scale.eval_rounds} rounds)",
        errors={"ours": ([r["ci_low"] for r in rows], [r["ci_high"] for r in rows])},
    )
    return {"rows": rows}
