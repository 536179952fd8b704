"""`table3`: eat_disks, disks eaten by the network and by the teacher on the same seeds (the paper's Table 3)."""

from __future__ import annotations

import os
from typing import Any

from activenav_research.reproduce.scales import PAPER
from activenav_research.reproduce.workspace import Workspace, markdown_table, write_outputs
from agent_client.plots import plot_bars
from agent_client.report import percent


def table3(ws: Workspace) -> dict[str, Any]:
    """Direct imitation on eat_disks, scored against the teacher on the same seeds."""
    d = ws.direct("eat_disks")
    e = ws.evaluation("eat_disks-direct", "eat_disks", d["model"], ws.scale.eval_rounds)
    paper = PAPER["eat_disks"]
    ratio = e["disks_eaten"] / e["teacher_disks_eaten"] if e["teacher_disks_eaten"] else None
    row = {
        "task": "eat_disks",
        "disks": e["disks_eaten"],
        "teacher_disks": e["teacher_disks_eaten"],
        "ratio": ratio,
        "disks_per_round": e["disks_per_round"],
        "rounds": e["rounds"],
        "test_error": d["model"]["test_error"],
        "paper_disks": paper["disks"],
        "paper_teacher_disks": paper["teacher_disks"],
        "paper_ratio": paper["ratio"],
        "paper_test_error": paper["test_error"],
        "goal": paper["goal"],
        "model_version": d["model"]["version"],
    }
    shown = {
        **row,
        "r": percent(ratio),
        "pr": percent(paper["ratio"]),
        "err": percent(d["model"]["test_error"]),
        "perr": percent(paper["test_error"]),
        "g": f"≥ {percent(paper['goal'])}",
        "p": f"{paper['disks']} / {paper['teacher_disks']}",
    }
    md = "# Table 3: eat_disks\n\n" + markdown_table(
        [shown],
        {
            "disks": "disks, ours",
            "teacher_disks": "teacher, same seeds",
            "r": "ours / teacher",
            "p": "the paper",
            "pr": "the paper's ratio",
            "err": "test error",
            "perr": "the paper's",
            "g": "goal",
            "rounds": "rounds",
        },
    )
    directory = write_outputs(ws, "table3", [row], md, {"rows": [row]})
    plot_bars(
        os.path.join(directory, "table3.png"),
        ["ours", "the paper"],
        {
            "network": [e["disks_eaten"] / max(e["rounds"], 1), paper["disks"] / 1000],
            "teacher": [e["teacher_disks_eaten"] / max(e["rounds"], 1), paper["teacher_disks"] / 1000],
        },
        "disks per round",
        "Table 3: eat_disks (network vs teacher, same seeds)",
    )
    return {"rows": [row]}
