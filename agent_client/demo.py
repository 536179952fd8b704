"""`agent-client demo`: everything at once, locally, on the shipped model.

Starts the simulator and prediction servers, evaluates the task's model (`--task`, reach_flag by default) with
several agents
sharing one predictor, prints the success rate and frames/s, and writes into its output directory an
annotated video of three rounds (`watch.py`: what the network sees, its probabilities and entropy, the
teacher's action; the first failed round among them when there is one), a captioned sheet of trajectories and
`report.html`, one page with all of it. `--from-scratch` first collects teacher demonstrations and trains a
network on them.
"""

from __future__ import annotations

import os
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from agent_client.active import ActiveConfig
from agent_client.collect import collect
from agent_client.evaluate import evaluate, load_records
from agent_client.launcher import LaunchError, Stack, train_model
from agent_client.links import PredictorLink, SimLink
from agent_client.lockstep import play_policy_round
from agent_client.plots import save_png, tile
from agent_client.policy import ARGMAX, Policy
from agent_client.report import Report, evaluation_rows, model_rows, percent
from agent_client.watch import label_panel, pick_seeds, watch_rounds, write_watch
from protocol.cli import command_line

SHIPPED = "models/{task}.safetensors"


MODELS_ENV = "ACTIVENAV_MODELS"  # a directory of the shipped models, for an install without the checkout


def shipped_model(task: str = "reach_flag") -> str:
    """The task's shipped model: `$ACTIVENAV_MODELS/TASK.safetensors` where that variable names a directory (a
    non-editable install), else `models/TASK.safetensors` in the working directory, else beside the installed
    package; a `LaunchError` naming the paths when there is none."""
    relative = SHIPPED.format(task=task)
    directory = os.environ.get(MODELS_ENV)
    if directory:
        named = os.path.join(directory, os.path.basename(relative))
        if os.path.exists(named):
            return named
        raise LaunchError(f"${MODELS_ENV} is {directory}, which holds no {os.path.basename(relative)}")
    if os.path.exists(relative):
        return relative
    beside = Path(__file__).resolve().parent.parent / relative
    if beside.exists():
        return str(beside)
    raise LaunchError(f"no shipped model found at {relative}; pass --model FILE or use --from-scratch")


def trajectories(sim: str, predictor: str, task: str, seeds: list[int], path: str,
                 policy: Policy = ARGMAX) -> list[dict[str, Any]]:  # fmt: skip
    """Top-down views of several rounds (the network acting by `policy`), each at its end, on one sheet, each
    panel captioned with its seed, outcome, frames and collisions (failures framed red); the rounds' final
    infos."""
    link, pred = SimLink(sim, name="sheet"), PredictorLink(predictor, name="sheet")
    images, infos = [], []
    try:
        for seed in seeds:
            info = play_policy_round(link, pred, task, seed, link.time_limit(task), policy=policy)
            success = None if task == "eat_disks" else bool(info["success"])
            images.append(label_panel(link.render_top(200), seed, success, info["frames"], info["collisions"],
                                      info.get("score")))  # fmt: skip
            infos.append({"seed": seed, **info})
    finally:
        link.close()
        pred.close()
    save_png(path, tile(images, columns=4))
    return infos


def show(sim: str, predictor: str, task: str, video_seeds: list[int], sheet_seeds: list[int], out: str, *,
         beta: float = ActiveConfig.beta, name: str = "demo", policy: Policy = ARGMAX) -> dict[str, Any]:  # fmt: skip
    """The pictures of a run, the network acting by `policy`: the rounds of `video_seeds` annotated
    (`watch.py`) as OUT/NAME.webm and OUT/NAME.mp4, and a captioned sheet of the trajectories of `sheet_seeds`
    (OUT/trajectories.png). Returns the paths and one row per watched round."""
    watched = watch_rounds(sim, predictor, task, video_seeds, beta, policy=policy)
    paths = write_watch(os.path.join(out, name), watched)
    sheet_path = os.path.join(out, "trajectories.png")
    trajectories(sim, predictor, task, sheet_seeds, sheet_path, policy)
    rows = [
        {
            "seed": w.seed,
            "outcome": w.outcome,
            "frames": w.info["frames"],
            "collisions": w.info["collisions"],
            "network = teacher": percent(w.agreement),
            "entropy > β": percent(w.above_beta),
        }
        for w in watched
    ]
    return {"video": paths[0], "videos": paths, "trajectories": sheet_path, "watched": rows, "beta": beta}


def page(out: str, title: str, task: str, summary: dict[str, Any] | None, shown: dict[str, Any],
         model: dict[str, Any], commands: list[str], rounds_file: str | None = None) -> str:  # fmt: skip
    """OUT/report.html for a demo or a watch: the evaluation's summary (if any), the annotated video, the
    watched rounds, the trajectory sheet, the model and the commands; its path."""
    report = Report(title, f"task {task}, model {model.get('name')} (version {model.get('version')})")
    if summary is not None:
        report.heading("Summary").table(evaluation_rows(summary))
    report.heading("What the network sees, and where it is unsure")
    report.video(shown["videos"], "Each round: the network's 120×90 input (left), the top view with the "
                 "trajectory, the network's probabilities (its choice yellow, the teacher's action <T), its "
                 f"output entropy against β = {shown['beta']:g} (red beyond the line: the teacher would be asked), "
                 "and the outcome at the end.")  # fmt: skip
    report.table(shown["watched"])
    report.heading("Trajectories").image(shown["trajectories"], "The rounds at their end, seed by seed; failures "
                                         "framed red.")  # fmt: skip
    report.heading("Model").table(model_rows(model))
    report.heading("Commands").code(commands)
    if rounds_file:
        report.link(rounds_file, "every round, as JSON lines")
    return report.write(os.path.join(out, "report.html"))


def serving(predictor: str) -> dict[str, Any]:
    """The predictor's `model_info`."""
    link = PredictorLink(predictor, name="report")
    try:
        return link.model_info()
    finally:
        link.close()


def watch(*, task: str, model: str | None, seeds: list[int] | None, rounds: int, count: int, seed: int, beta: float,
          out: str, sim: list[str] | None = None, predictor: str | None = None, policy: Policy = ARGMAX,
          progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """`agent-client watch`: annotated rounds of any model, task and seeds (the network acting by `policy`),
    with OUT/report.html.

    Without `seeds`, first evaluates `rounds` rounds from `seed` (the network only) and watches `count` of them,
    the first failure among them when there is one; the sheet shows every evaluated round up to 8."""
    os.makedirs(out, exist_ok=True)
    with ExitStack() as stack:
        if not sim or not predictor:
            local = stack.enter_context(Stack(None if predictor else model or shipped_model(task)))
            sim, predictor = sim or [local.simulator], predictor or local.predictor
        summary, rounds_file = None, None
        if seeds:
            video_seeds, sheet_seeds = list(seeds), list(seeds)
        else:
            rounds_file = os.path.join(out, "rounds.jsonl")
            if os.path.exists(rounds_file):
                os.remove(rounds_file)  # a fresh run, like the demo
            summary = evaluate(sim, predictor, task=task, rounds=rounds, seed=seed, teacher_rounds=False,
                               policy=policy, out=rounds_file, progress=progress)  # fmt: skip
            records = load_records(rounds_file)
            video_seeds, sheet_seeds = pick_seeds(records, count), pick_seeds(records, 8)
        shown = show(sim[0], predictor, task, video_seeds, sheet_seeds, out, beta=beta, name="watch", policy=policy)
        model_info = serving(predictor)
    report = page(out, f"ActiveNav watch: {task}", task, summary, shown, model_info, [command_line()], rounds_file)
    for row in shown["watched"]:
        print(f"seed {row['seed']}: {row['outcome']} in {row['frames']} frames; network = teacher on "
              f"{row['network = teacher']} of frames, entropy > β on {row['entropy > β']}")  # fmt: skip
    print(f"report: {report}\nvideo: {shown['video']}", flush=True)
    return {"report": report, **shown, "summary": summary, "model": model_info.get("name")}


def train_from_scratch(sim: str, task: str, out_dir: str, frames: int, epochs: int, progress: bool) -> str:
    """Collect teacher frames and train a paper_cnn on them (a separate training process)."""
    data = os.path.join(out_dir, "demo-data")
    collect([sim], task=task, frames=frames, seed=0, out=data, agents=16, resume=True, progress=progress)
    model = os.path.join(out_dir, "from_scratch.safetensors")
    train_model([data], model, network="paper_cnn", epochs=epochs, progress=progress)
    return model


def demo(
    *,
    model: str | None,
    task: str = "reach_flag",
    out: str,
    rounds: int,
    agents: int,
    seed: int,
    from_scratch: bool,
    policy: Policy = ARGMAX,
    scratch_frames: int = 6000,
    scratch_epochs: int = 4,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the demo, the network acting by `policy`; returns its figures."""
    os.makedirs(out, exist_ok=True)
    started = time.perf_counter()
    if from_scratch:
        with Stack(None) as stack:
            model = train_from_scratch(stack.simulator, task, out, scratch_frames, scratch_epochs, progress)
    model = model or shipped_model(task)
    with Stack(model) as stack:
        print(f"simulator at {stack.simulator}, predictor at {stack.predictor} serving {model}", flush=True)
        rounds_file = os.path.join(out, "rounds.jsonl")
        if os.path.exists(rounds_file):
            os.remove(rounds_file)  # a demo is a fresh run
        summary = evaluate([stack.simulator], stack.predictor, task=task, rounds=rounds, seed=seed,
                           agents=agents, policy=policy, out=rounds_file, progress=progress)  # fmt: skip
        records = load_records(rounds_file)
        shown = show(stack.simulator, stack.predictor, task, pick_seeds(records, 3), pick_seeds(records, 8), out,
                     policy=policy)  # fmt: skip
        model_info = serving(stack.predictor)
    commands = [command_line(), f"# the same without the pictures:\nagent-client evaluate --task {task} --model "
                f"{model} --rounds {rounds} --seed {seed} --agents {agents} --policy {policy}"]  # fmt: skip
    report = page(out, f"ActiveNav demo: {task}", task, summary, shown, model_info, commands, rounds_file)
    if "success_rate" in summary:
        low, high = summary["success_ci95"]
        score = (f"success {summary['success_rate'] * 100:.1f}% (95% CI {low * 100:.1f}-{high * 100:.1f}%) over "
                 f"{summary['rounds']} rounds, teacher {summary['teacher_success_rate'] * 100:.1f}%")  # fmt: skip
    else:
        score = (f"{summary['disks_eaten']} disks in {summary['rounds']} rounds, teacher "
                 f"{summary['teacher_disks_eaten']} on the same seeds")  # fmt: skip
    print(f"{task}: {score}; {summary['frames_per_s']:.0f} simulator frames/s with {agents} lock-step agents sharing "
          "one predictor", flush=True)  # fmt: skip
    print(f"report: {report}\nvideo: {shown['video']}\ntrajectories: {shown['trajectories']}\n"
          f"took {time.perf_counter() - started:.0f} s", flush=True)  # fmt: skip
    return {**summary, "model": model, "report": report, "video": shown["video"], "trajectories": shown["trajectories"],
            "watched": shown["watched"]}  # fmt: skip
