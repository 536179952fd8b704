"""`fig9`: reach_flag's success against the time limit, read off table2's rounds (the paper's Figure 9)."""

from __future__ import annotations

import os
from typing import Any

from activenav_research.reproduce.workspace import Workspace, markdown_table, write_outputs
from agent_client.evaluate import load_records, success_curve
from agent_client.plots import plot_lines
from agent_client.report import percent
from agent_client.stats import wilson_interval


def fig9(ws: Workspace) -> dict[str, Any]:
    """Success against the time limit for reach_flag, from table2's rounds."""
    d = ws.direct("reach_flag")
    e = ws.evaluation("reach_flag-direct", "reach_flag", d["model"], ws.scale.eval_rounds)
    rows = success_curve(load_records(ws.file(e)), e["time_limit"], list(ws.scale.sweep))
    for row in rows:
        n = e["rounds"]
        row["ci_low"], row["ci_high"] = wilson_interval(round(row["success_rate"] * n), n)
    shown = [
        {
            "f": f"{r['fraction']:g}",
            "frames": f"{r['frames']:.0f}",
            "n": percent(r["success_rate"]),
            "ci": f"{percent(r['ci_low'])}–{percent(r['ci_high'])}",
            "t": percent(r["teacher_success_rate"]),
        }
        for r in rows
    ]
    md = (
        "# Figure 9: reach_flag, success against the time limit\n\n"
        + markdown_table(
            shown, {"f": "fraction of the limit", "frames": "frames", "n": "network", "ci": "95 % CI", "t": "teacher"}
        )
        + "\nThe paper shows this curve as a plot only (no numbers to set beside ours).\n"
    )
    directory = write_outputs(ws, "fig9", rows, md, {"rows": rows, "time_limit": e["time_limit"]})
    x = [r["fraction"] for r in rows]
    plot_lines(
        os.path.join(directory, "fig9.png"),
        x,
        {"network": [r["success_rate"] for r in rows], "teacher": [r["teacher_success_rate"] for r in rows]},
        f"fraction of the time limit ({e['time_limit']} frames)",
        "success rate",
        f"Figure 9: reach_flag ({e['rounds']} rounds)",
        bands={"network": ([r["ci_low"] for r in rows], [r["ci_high"] for r in rows])},
    )
    return {"rows": rows}
