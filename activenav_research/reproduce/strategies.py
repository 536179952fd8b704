"""`strategies`: every query strategy of `agent-client active` against more demonstrations, on every task.

For each task, one starting model (the task's frame network with `heads` members and a `dropout` rate,
trained on `base_frames` teacher frames) is where every run starts. Each strategy (`TABLE`) then runs
`iterations` iterations of `budget` labels for each run seed; `demonstrations` spends the same labels on
the teacher's own rounds instead: at iteration k, `budget` more frames (kept with the scale's `keep`) of
the rounds that the strategies' agents start at that iteration (`active_seed(seed, k, 0)` on), and the
same fine-tune from the previous iteration's model on the aggregated set. Every point plays the same
evaluation rounds (paired), whose outcomes are kept per round.

Every strategy that thresholds a score queries the same share of the starting model's frames: `calibrate`
plays that model for `calibration_frames` frames of rounds no run plays, and sets entropy's β (which
`random` and `gated` open at too), `margin`'s margin, and `ensemble`'s and `bald`'s thresholds where each
score marks `query_rate` of those frames as least sure (`gated` hands back below entropy's quantile at
twice that rate). The strategies then differ in which frames they ask about, not in how often; `dagger`
labels every frame it visits.

Per task: `TASK.png` (success, or disks relative to the teacher, against labels queried; one line per
strategy with its pooled 95 % band), `TASK-interventions.png` (against teacher interventions: a run of
consecutive queried frames, or a demonstrated round, counts once); and `strategies.md`, a table per
iteration: labels, interventions, score (pooled over the seeds' rounds), the paired difference with more
demonstrations (its 95 % interval, McNemar's p for success, a paired z for disks), the smallest difference
the design would detect (80 % power), test error and wall time.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from contextlib import closing
from typing import Any, ClassVar

import numpy as np

from activenav_research.reproduce.scales import DEMONSTRATIONS, StrategiesScale
from activenav_research.reproduce.workspace import StepMissing, Workspace, markdown_table, write_outputs
from agent_client.active import ActiveConfig, act_and_query
from agent_client.collect import collect
from agent_client.evaluate import load_records
from agent_client.links import PredictorLink, SimVecLink
from agent_client.plots import plot_lines
from agent_client.report import percent
from agent_client.seeds import active_seed
from agent_client.stats import mcnemar_p, ratio_interval, wilson_interval
from agent_client.strategies import Strategy, margin
from protocol.dataset import DatasetWriter, load_dataset, world_of

TABLE = ("entropy", "random", "dagger", "margin", "ensemble", "bald", "gated")  # every strategy `active` ships
Z95, Z80 = 1.959964, 0.841621  # two-sided 95 % and 80 % power


def strategies(ws: Workspace) -> dict[str, Any]:
    """The table: every strategy and more demonstrations, on every task of the scale, seed by seed."""
    st = ws.scale.strategies
    if st is None:
        raise ValueError(f"strategies has no sizes at the {ws.scale.name} scale")
    starts = {task: _start(ws, st, task, network) for task, network in st.tasks}
    curves: dict[str, dict[str, dict[int, list[dict[str, Any]]]]] = {t: {} for t in starts}  # by arm, by seed
    missing: list[str] = []
    for seed in range(st.seeds):  # seed by seed: a run stopped part-way has whole comparisons so far
        for task, start in starts.items():
            for strategy in (*(st.strategies or TABLE), DEMONSTRATIONS):
                try:
                    if strategy == DEMONSTRATIONS:
                        curve = _demonstrations(ws, st, task, start, seed)
                    else:
                        curve = _run(ws, st, task, start, strategy, seed)
                except StepMissing as exc:  # report-only: the runs finished so far
                    missing.append(str(exc.args[0]))
                    continue
                curves[task].setdefault(strategy, {})[seed] = curve
    rows = []
    for task, start in starts.items():
        if DEMONSTRATIONS not in curves[task]:
            continue
        rows += _task_rows(ws, st, task, start, curves[task])
    if not rows:
        raise StepMissing(f"strategies has no finished run of more demonstrations yet; missing {missing[:3]}")
    directory = write_outputs(ws, "strategies", rows, _markdown(ws, st, starts, rows, missing), {
        "rows": rows, "missing_runs": missing,
        "starts": {t: {k: s[k] for k in ("frames", "score", "teacher", "calibration")} for t, s in starts.items()},
    })  # fmt: skip
    for task in starts:
        _plots(directory, task, [r for r in rows if r["task"] == task])
    return {"rows": rows, "missing_runs": missing}


# -- the runs ------------------------------------------------------------------------------------------------


def _start(ws: Workspace, st: StrategiesScale, task: str, network: str) -> dict[str, Any]:
    """A task's starting model (heads and dropout), its data, test set and evaluation on the curve's rounds."""
    data = ws.dataset(task, "train", st.base_frames, ws.scale.keep)
    test = ws.dataset(task, "test", st.test_frames)
    name = f"{task}-{network}-committee-{st.base_frames}"
    model = ws.model(name, [data], [test], ws.scale.epochs, network=network,
                     recipe={"heads": st.heads, "dropout": st.dropout})  # fmt: skip
    evaluation = ws.evaluation(name, task, model, st.curve_rounds)
    records = load_records(ws.file(evaluation))
    return {"data": data, "test": test, "model": model, "evaluation": evaluation, "network": network,
            "frames": data["samples"], "records": records, "score": _score(task, records),
            "teacher": _score(task, records, teacher=True),
            "calibration": calibrate(ws, st, task, name, model)}  # fmt: skip


class _Probe(Strategy):
    """Queries nothing; keeps each visited frame's entropy, top-two margin and scores."""

    name = source = "probe"
    parameters: ClassVar[dict[str, float]] = {"passes": 16}

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        super().__init__(rng, beta, **params)
        self.seen: dict[str, list[float]] = {"entropy": [], "margin": [], "disagreement": [], "bald": []}

    def request(self) -> dict[str, Any]:
        return {"scores": ["disagreement", "bald"], "passes": int(self.params["passes"])}

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        for key, value in (("entropy", prediction["entropy"]), ("margin", margin(prediction)),
                           *prediction["scores"].items()):  # fmt: skip
            self.seen[key].append(value)
        return False


def calibrate(ws: Workspace, st: StrategiesScale, task: str, name: str, model: dict) -> dict[str, Any]:
    """Each thresholded strategy's threshold where it queries `query_rate` of the starting model's frames: the
    model plays `calibration_frames` frames of the active-learning rounds of run seed 0, iteration 0 (which no
    run plays: their iterations start at 1), and each threshold is its score's quantile there. Returns `beta`
    (entropy's, also `random`'s and `gated`'s), `params` by strategy and the frames played."""

    def make() -> dict[str, Any]:
        probe = _Probe(np.random.default_rng(0), ws.scale.beta)
        predictor = ws.predictor(ws.file(model))
        cfg = ActiveConfig(task=task, data="", run_dir="", labels_per_iteration=1,
                           max_frames_per_iteration=st.calibration_frames, agents=ws.scale.agents)  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp, closing(SimVecLink(ws.sim, name="calibrate")) as sim, \
                closing(PredictorLink(predictor, name="calibrate")) as link:  # fmt: skip
            writer = DatasetWriter(tmp, action_names=sim.actions, frame_shape=sim.frame_shape)
            act_and_query(sim, link, writer, cfg, 0, False, strategy=probe)
        seen = {k: np.array(v) for k, v in probe.seen.items()}
        q = st.query_rate
        beta = float(np.quantile(seen["entropy"], 1 - q))
        params = {"margin": {"margin": float(np.quantile(seen["margin"], q))},
                  "ensemble": {"threshold": float(np.quantile(seen["disagreement"], 1 - q))},
                  "bald": {"threshold": float(np.quantile(seen["bald"], 1 - q))},
                  "gated": {"close": float(np.quantile(seen["entropy"], max(0.0, 1 - 2 * q)))}}  # fmt: skip
        return {"beta": beta, "params": params, "frames": len(seen["entropy"])}

    settings = {"frames": st.calibration_frames, "query_rate": st.query_rate, "model": model["version"]}
    return ws.step(f"calibration:{name}", make, settings)


def _run(ws: Workspace, st: StrategiesScale, task: str, start: dict, strategy: str, seed: int) -> list[dict]:
    """One strategy's run: its curve, each point with its rounds' records."""
    params = start["calibration"]["params"].get(strategy, {})
    name = f"strategies/{task}/{strategy}-seed{seed}"
    curve = ws.active(name, task, start["model"], start["data"], start["test"], strategy=strategy, teacher="memory",
                      seed=seed, budget=st.budget, iterations=st.iterations, start=start["evaluation"],
                      params=params, rounds=st.curve_rounds, beta=start["calibration"]["beta"])  # fmt: skip
    run_dir = os.path.join(ws.root, name)
    out, interventions = [], 0
    for point in curve:  # the counts so far (a curve's are each iteration's own)
        records = start["records"] if point["iteration"] == 0 else load_records(
            os.path.join(run_dir, point["rounds_file"]))  # fmt: skip
        interventions += point["interventions"]
        out.append({**point, "queried": point["labels"] - start["frames"], "interventions": interventions,
                    "records": records})  # fmt: skip
    return out


def _demonstrations(ws: Workspace, st: StrategiesScale, task: str, start: dict, seed: int) -> list[dict]:
    """More demonstrations at the strategies' budgets: iteration k adds `budget` teacher frames of the rounds the
    strategies' agents start at iteration k, fine-tuned from iteration k - 1's model as `active` fine-tunes."""
    s = ws.scale
    base = start["model"]
    curve = [{"iteration": 0, "labels": start["frames"], "queried": 0, "interventions": 0,
              "test_error": base["test_error"], "wall_s": 0.0, "records": start["records"]}]  # fmt: skip
    data, model, rounds = [start["data"]], base, 0
    for k in range(1, st.iterations + 1):
        more = demonstrated(ws, task, st.budget, s.keep, active_seed(seed, k, 0))
        data.append(more)
        rounds += more["rounds"]
        name = f"{base['step'].removeprefix('model:')}-demonstrations-seed{seed}-{k:02d}"
        model = ws.model(name, data, [start["test"]], s.fine_tune_epochs, network=start["network"], seed=seed,
                         init=model, extra=s.fine_tune_args)  # fmt: skip
        evaluation = ws.evaluation(name, task, model, st.curve_rounds, teacher_rounds=False)
        wall = ws.wall_s([more["step"], model["step"], evaluation["step"]])
        curve.append({"iteration": k, "labels": model["samples"], "queried": model["samples"] - start["frames"],
                      "interventions": rounds, "test_error": model["test_error"], "wall_s": wall,
                      "records": load_records(ws.file(evaluation))})  # fmt: skip
    return curve


def demonstrated(ws: Workspace, task: str, frames: int, keep: float, first: int) -> dict[str, Any]:
    """Exactly `frames` frames of the memory teacher's rounds from round seed `first` on, each kept with
    probability `keep` (the first `frames` a collection of whole rounds stored); `rounds`: the rounds they
    come from."""
    name = f"{task}-memory-demonstrated-{frames}-keep{keep:g}-from{first}"
    out = ws.path("data", name)

    def make() -> dict[str, Any]:
        rounds = out + ".rounds"
        shutil.rmtree(rounds, ignore_errors=True)
        collect([ws.sim], task=task, frames=frames, seed=first, out=rounds, agents=ws.scale.agents, keep=keep,
                progress=ws.progress)  # fmt: skip
        samples, manifest = load_dataset(rounds)
        shutil.rmtree(out, ignore_errors=True)
        writer = DatasetWriter(out, action_names=manifest["action_names"], frame_shape=manifest["frame_shape"],
                               world=world_of(manifest))  # fmt: skip
        for i in range(frames):
            writer.add(samples.frames[i], int(samples.actions[i]), task=str(samples.task[i]),
                       source=str(samples.source[i]), seed=int(samples.seed[i]), episode=int(samples.episode[i]),
                       step=int(samples.step[i]))  # fmt: skip
        writer.close()
        shutil.rmtree(rounds)
        return {"path": out, "samples": frames, "rounds": len(set(samples.episode[:frames].tolist()))}

    return ws.step(f"data:{name}", make)


# -- the measures --------------------------------------------------------------------------------------------


def _score(task: str, records: list, teacher: bool = False) -> float:
    """Success rate, or eat_disks' disks per round (the teacher's on the same rounds with `teacher`)."""
    if task == "eat_disks":
        return float(np.mean([(r.teacher_score if teacher else r.score) or 0 for r in records]))
    return float(np.mean([bool(r.teacher_success if teacher else r.success) for r in records]))


def _outcomes(task: str, records: list) -> np.ndarray:
    """Each round's outcome in round order: success 0/1, or disks eaten."""
    ordered = sorted(records, key=lambda r: r.round)
    return np.array([r.score if task == "eat_disks" else float(bool(r.success)) for r in ordered], np.float64)


def _pooled(task: str, points: list[dict], teacher_disks: np.ndarray) -> dict[str, float]:
    """One point over the seeds' runs: score and 95 % interval pooled over every run's rounds (eat_disks: disks
    relative to the teacher's on the same rounds, a bootstrap over the pairs)."""
    outcomes = np.concatenate([_outcomes(task, p["records"]) for p in points])
    if task == "eat_disks":
        teacher = np.tile(teacher_disks, len(points))
        low, high = ratio_interval(outcomes, teacher)
        return {"score": outcomes.sum() / max(teacher.sum(), 1e-9), "low": low, "high": high}
    low, high = wilson_interval(int(outcomes.sum()), len(outcomes))
    return {"score": float(outcomes.mean()), "low": low, "high": high}


def paired(task: str, mine: list[dict], theirs: list[dict], teacher_disks: np.ndarray) -> dict[str, float]:
    """The paired difference between two arms' points of one iteration, seed by seed on the same rounds: the
    mean difference (eat_disks: in disks relative to the teacher's mean), its 95 % interval, a two-sided p
    (McNemar's exact test for success, a paired z for disks) and the smallest difference this many pairs would
    detect with 80 % power at the spread seen."""
    a = np.concatenate([_outcomes(task, p["records"]) for p in mine])
    b = np.concatenate([_outcomes(task, p["records"]) for p in theirs])
    n = min(len(a), len(b))
    d = a[:n] - b[:n]
    scale = float(teacher_disks.mean()) if task == "eat_disks" and teacher_disks.mean() > 0 else 1.0
    sd = float(d.std(ddof=1)) if n > 1 else 0.0
    half = Z95 * sd / math.sqrt(max(n, 1))
    if task == "eat_disks":
        z = d.mean() / (sd / math.sqrt(n)) if sd > 0 else 0.0
        p = math.erfc(abs(z) / math.sqrt(2))
    else:
        p = mcnemar_p(int((d > 0).sum()), int((d < 0).sum()))
    detectable = (Z95 + Z80) * sd / math.sqrt(max(n, 1))
    return {"difference": d.mean() / scale, "diff_low": (d.mean() - half) / scale,
            "diff_high": (d.mean() + half) / scale, "p": p, "detectable": detectable / scale, "pairs": n}  # fmt: skip


def _task_rows(ws: Workspace, st: StrategiesScale, task: str, start: dict,
               curves: dict[str, dict[int, list[dict]]]) -> list[dict[str, Any]]:  # fmt: skip
    """Every point of every arm of one task, pooled over its seeds, with the paired difference against more
    demonstrations of the same seeds at the same iteration."""
    teacher = np.array([r.teacher_score or 0 for r in sorted(start["records"], key=lambda r: r.round)], np.float64)
    rows = []
    demonstrations = curves[DEMONSTRATIONS]
    for strategy, by_seed in curves.items():
        runs = list(by_seed.values())
        seeds = len(runs)
        for k in range(min(len(c) for c in runs)):
            points = [c[k] for c in runs]
            pooled = _pooled(task, points, teacher)
            row = {
                "task": task, "strategy": strategy, "iteration": k, "seeds": seeds,
                "labels": float(np.mean([p["labels"] for p in points])),
                "queried": float(np.mean([p["queried"] for p in points])),
                "interventions": float(np.mean([p["interventions"] for p in points])),
                "score": pooled["score"], "ci_low": pooled["low"], "ci_high": pooled["high"],
                "test_error": _mean([p["test_error"] for p in points]),
                "wall_s": _mean([p.get("wall_s", "") for p in points]),
            }  # fmt: skip
            # against the demonstration runs of the same seeds (run seed r of both is the same rounds' seed)
            if k > 0 and strategy != DEMONSTRATIONS and all(len(demonstrations.get(r, ())) > k for r in by_seed):
                row.update(paired(task, points, [demonstrations[r][k] for r in by_seed], teacher))
            rows.append(row)
    return rows


def _mean(values: list[Any]) -> float | str:
    numbers = [v for v in values if isinstance(v, int | float)]
    return float(np.mean(numbers)) if numbers else ""


# -- the outputs ---------------------------------------------------------------------------------------------


def _measure(task: str) -> str:
    return "disks eaten / teacher's" if task == "eat_disks" else "success rate"


def _plots(directory: str, task: str, rows: list[dict[str, Any]]) -> None:
    arms = list(dict.fromkeys(r["strategy"] for r in rows))
    for x, suffix in (("queried", ""), ("interventions", "-interventions")):
        mine = {a: [r for r in rows if r["strategy"] == a] for a in arms}
        plot_lines(os.path.join(directory, f"{task}{suffix}.png"), [], {a: [r["score"] for r in v] for a, v in
                   mine.items()}, "labels queried" if x == "queried" else "teacher interventions", _measure(task),
                   f"{task}: query strategies against more demonstrations\n(pooled over run seeds, 95 % bands)",
                   bands={a: ([r["ci_low"] for r in v], [r["ci_high"] for r in v]) for a, v in mine.items()},
                   xs={a: [r[x] for r in v] for a, v in mine.items()})  # fmt: skip


def _markdown(ws: Workspace, st: StrategiesScale, starts: dict[str, dict], rows: list[dict],
              missing: list[str]) -> str:  # fmt: skip
    def cell(r: dict[str, Any]) -> dict[str, Any]:
        shown = f"{r['score']:.3f}" if r["task"] == "eat_disks" else percent(r["score"])
        band = (f"{r['ci_low']:.3f}–{r['ci_high']:.3f}" if r["task"] == "eat_disks"
                else f"{percent(r['ci_low'])}–{percent(r['ci_high'])}")  # fmt: skip
        out = {**r, "sc": shown, "ci": band, "lq": f"{r['queried']:.0f}", "iv": f"{r['interventions']:.0f}",
               "err": percent(r["test_error"]) if r["test_error"] != "" else "—",
               "wall": f"{r['wall_s'] / 60:.1f}" if r["wall_s"] != "" else "—"}  # fmt: skip
        if "difference" in r:
            fmt = (lambda v: f"{v:+.3f}") if r["task"] == "eat_disks" else (lambda v: f"{100 * v:+.1f}")
            out["vs"] = f"{fmt(r['difference'])} ({fmt(r['diff_low'])} to {fmt(r['diff_high'])})"
            out["p"] = f"{r['p']:.2g}"
            out["mde"] = fmt(r["detectable"]).lstrip("+")
        return out

    iterations = sorted({r["iteration"] for r in rows} - {0})
    starting = [{"task": t, "network": s["network"], "frames": s["frames"], "beta": f"{s['calibration']['beta']:.3f}",
                 "thresholds": ", ".join(f"{k} {next(iter(v.values())):.3g}"
                                         for k, v in s["calibration"]["params"].items()),
                 "score": f"{s['score']:.2f} disks/round" if t == "eat_disks" else percent(s["score"]),
                 "teacher": f"{s['teacher']:.2f} disks/round" if t == "eat_disks" else percent(s["teacher"])}
                for t, s in starts.items()]  # fmt: skip
    seeds = sorted({r["seeds"] for r in rows})
    start_columns = {"task": "task", "network": "network", "frames": "frames", "score": "starting score",
                     "teacher": "teacher, same rounds", "beta": "β", "thresholds": "thresholds"}  # fmt: skip
    columns = {"task": "task", "strategy": "strategy", "lq": "labels queried", "iv": "interventions",
               "sc": "score (pooled)", "ci": "95 % CI", "vs": "Δ vs demonstrations", "p": "p",
               "mde": "detectable Δ", "err": "test error", "wall": "min / iteration"}  # fmt: skip
    text = (
        "# Query strategies against more demonstrations\n\n"
        f"Every task starts from one model: its frame network with {st.heads} heads and dropout {st.dropout:g}, "
        f"trained ({ws.scale.epochs} epochs) on {st.base_frames} teacher frames (kept with probability "
        f"{ws.scale.keep:g}), the same for every strategy. Each run: {st.iterations} iterations of {st.budget} "
        f"labels, fine-tuned {ws.scale.fine_tune_epochs} epochs from the last model; every thresholded strategy "
        f"set to query {percent(st.query_rate)} of the starting model's frames (its calibration, below); "
        f"{st.curve_rounds} paired evaluation rounds per point; run seeds per cell: {seeds}. "
        f"`{DEMONSTRATIONS}`: the same labels as the teacher's own rounds (those the strategies' agents start, "
        "kept with the same probability), fine-tuned the same way; its interventions are the rounds it "
        "demonstrated. Δ: the paired difference with more demonstrations on the same seeds and rounds "
        "(percentage points; eat_disks: disks relative to the teacher's), its 95 % interval, p (McNemar; "
        "eat_disks: paired z), and the smallest difference this design detects with 80 % power.\n\n"
        "## Starting models\n\n"
        + markdown_table(starting, start_columns)
        + "".join(
            f"\n## After iteration {k} ({k * st.budget} labels each)\n\n"
            + markdown_table([cell(r) for r in rows if r["iteration"] == k], columns)
            for k in iterations
        )
        + "\nA strategy that visited 20 frames per label without spending its budget (its network sure of them "
        "by the calibrated threshold) stopped there: its labels queried say so.\n"
    )
    if missing:
        text += f"\nRuns not finished yet: {len(missing)} (the table holds the seeds finished).\n"
    return text
