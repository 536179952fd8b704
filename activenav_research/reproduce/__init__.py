"""`activenav-research reproduce EXPERIMENT`: the paper's tables and figures, one command each.

Experiments (each writes `EXP.csv`, `EXP.md`, `EXP.png` and `summary.json` under `OUT/EXP/`; every run
rewrites `OUT/report.html`, one page with every finished experiment):

- `table2`: direct imitation on reach_flag, reach_correct_object and follow_line: train, test error on other
  seeds' frames, success over the evaluation rounds with 95 % intervals, the teacher on the same seeds.
- `table3`: eat_disks: disks eaten by the network and by the teacher on the same seeds, test error.
- `fig8`: active learning on follow_line from a model trained on a small set: success and test error against
  labels queried, for entropy, random (entropy's query rate) and DAgger at equal label budgets, several run
  seeds, paired evaluation seeds; full-data direct imitation beside it.
- `fig9`: success against the time limit for reach_flag (read off table2's rounds).
- `search`: active learning on reach_flag and reach_correct_object, queries answered by the memory teacher
  and by the visual teacher.
- `recipes`: direct imitation again where table2 (table3) missed its goal, with a change or two each (the
  visual teacher's demonstrations, twice the demonstrations, the RGB network, another training seed, or the
  network acting by a draw from its output), on the same evaluation rounds as the table's row.
- `strategies`: every query strategy of `agent-client active` against more demonstrations at equal labels,
  on all four tasks, several run seeds, paired rounds (`strategies`).

Every step (a data set, a model, an evaluation, an active-learning run) is cached in `OUT/steps.json` with
its wall time once finished, and is itself resumable (collection and evaluation append, active learning
continues after its last iteration): a rerun with `--resume` does only what is missing. Experiments share
steps (fig8 and fig9 use table2's models and rounds). Seeds come from `agent_client.seeds` only.
`quick` runs everything end to end in small numbers; `paper` is the paper's protocol.

Modules: `scales` (the scales and the recipes' rows), `workspace` (cached, resumable steps and the
servers), one module per experiment (`table2`, `table3`, `fig8`, `fig9`, `search`, `recipes`,
`strategies`); this one
runs them.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from typing import Any

from activenav_research.reproduce.fig8 import fig8
from activenav_research.reproduce.fig9 import fig9
from activenav_research.reproduce.recipes import recipes
from activenav_research.reproduce.scales import EXPERIMENTS, SCALES, Recipe, Scale
from activenav_research.reproduce.search import by_teacher_length, search
from activenav_research.reproduce.strategies import strategies
from activenav_research.reproduce.table2 import table2
from activenav_research.reproduce.table3 import table3
from activenav_research.reproduce.workspace import StepMissing, Workspace, export_workspace
from agent_client.report import Report

__all__ = [
    "EXPERIMENTS",
    "SCALES",
    "Recipe",
    "Scale",
    "StepMissing",
    "Workspace",
    "by_teacher_length",
    "export_workspace",
    "reproduce",
    "results_page",
]


RUNNERS: dict[str, Callable[[Workspace], dict[str, Any]]] = {
    "table2": table2,
    "table3": table3,
    "fig8": fig8,
    "fig9": fig9,
    "search": search,
    "recipes": recipes,
    "strategies": strategies,
}


def reproduce(experiments: list[str], *, scale: str, out: str, resume: bool, progress: bool = True,
              report_only: bool = False, ray: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Run the named experiments (in the order given) in the workspace `out`; returns their summaries.
    `report_only`: make nothing, write the outputs from the steps finished so far (fig8: the runs finished).
    `ray`: the servers and the collections' and evaluations' agents on that Ray cluster (`--ray`)."""
    unknown = [e for e in experiments if e not in RUNNERS]
    if unknown or scale not in SCALES:
        raise ValueError(
            f"unknown experiment {unknown} or scale {scale!r}: experiments are {list(EXPERIMENTS)} "
            f"(or all), scales {list(SCALES)}"
        )
    results = {}
    with Workspace(out, SCALES[scale], resume=resume or report_only, progress=progress,
                   report_only=report_only, ray=ray) as ws:  # fmt: skip
        for name in experiments:
            started = time.perf_counter()
            ws.used = []
            results[name] = RUNNERS[name](ws)
            results[name]["outputs"] = os.path.join(ws.root, name)
            results[name]["wall_s"] = ws.wall_s(ws.used)
            results[name]["this_run_s"] = round(time.perf_counter() - started, 1)
            resume = True
        results_page(ws)
    return results


def results_page(ws: Workspace) -> str:
    """OUT/report.html: every experiment finished in the workspace (its table, notes and plots, in the order
    of `EXPERIMENTS`), the steps behind them with their wall times and model versions, and the commands that
    make them."""
    shown = os.path.relpath(ws.root)  # as the commands below would be typed from here
    shown = ws.root if shown.startswith("..") else shown
    report = Report(f"ActiveNav: the paper reproduced ({ws.scale.name} scale)", f"workspace {shown}")
    done = [e for e in EXPERIMENTS if os.path.exists(os.path.join(ws.root, e, "summary.json"))]
    for exp in done:
        directory = os.path.join(ws.root, exp)
        with open(os.path.join(directory, f"{exp}.md")) as fh:
            report.markdown(fh.read())
        for name in sorted(os.listdir(directory), key=lambda n: (n != f"{exp}.png", n)):  # its main plot first
            if name.endswith(".png"):
                report.image(os.path.join(directory, name), f"{exp}: {name}")
        report.link(os.path.join(directory, f"{exp}.csv"), f"{exp} as CSV")
        for run in sorted(os.listdir(directory)):  # active-learning runs keep a page of their own
            if os.path.exists(os.path.join(directory, run, "report.html")):
                report.link(os.path.join(directory, run, "report.html"), f"{exp}: the run {run}")
    if not done:
        report.paragraph("No experiment has finished in this workspace yet.")
    steps = []
    for name, step in ws.state["steps"].items():
        result = step["result"]
        detail = {k: result[k] for k in ("version", "model_version", "test_error", "success_rate", "samples")
                  if k in result}  # fmt: skip
        steps.append({"step": name, "minutes": round(step["wall_s"] / 60, 1), "result": json.dumps(detail)})
    report.heading("Steps").table(steps)
    report.heading("Commands").code(
        [f"activenav-research reproduce {e} --scale {ws.scale.name} --out {shown} --resume" for e in EXPERIMENTS]
        + [f"activenav-research reproduce all --scale {ws.scale.name} --out {shown} --report  # the outputs only"]
    )
    return report.write(os.path.join(ws.root, "report.html"))
