"""`agent-client demo`: everything at once, locally, on the shipped model.

Starts the simulator and prediction servers, evaluates the task's model (`--task`, reach_flag by default) with
several agents
sharing one predictor, prints the success rate and frames/s, and writes a video (first person beside the
top-down view) and a sheet of trajectories. `--from-scratch` first collects teacher demonstrations and
trains a network on them.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from agent_client.collect import collect
from agent_client.evaluate import evaluate
from agent_client.launcher import LaunchError, Stack, train_model
from agent_client.links import PredictorLink, SimLink
from agent_client.lockstep import play_policy_round
from agent_client.plots import save_png, side_by_side, tile, write_video

SHIPPED = "models/{task}.safetensors"


def shipped_model(task: str = "reach_flag") -> str:
    """The task's shipped model: `models/TASK.safetensors` in the working directory, else beside the installed
    package; a `LaunchError` naming the path when there is none."""
    relative = SHIPPED.format(task=task)
    if os.path.exists(relative):
        return relative
    beside = Path(__file__).resolve().parent.parent / relative
    if beside.exists():
        return str(beside)
    raise LaunchError(f"no shipped model found at {relative}; pass --model FILE or use --from-scratch")


def record_video(sim: str, predictor: str, task: str, seed: int, path: str) -> dict[str, Any]:
    """Play one round and write it as MP4: first person beside the top-down view with the trajectory."""
    link, pred = SimLink(sim, name="video"), PredictorLink(predictor, name="video")
    frames: list[np.ndarray] = []
    try:

        def keep(frame: np.ndarray, _: object) -> None:
            frames.append(side_by_side(frame, link.render_top(240)))

        info = play_policy_round(link, pred, task, seed, link.time_limit(task), on_frame=keep)
    finally:
        link.close()
        pred.close()
    write_video(path, frames, fps=20)
    return info


def trajectories(sim: str, predictor: str, task: str, seeds: list[int], path: str) -> None:
    """Top-down views of several rounds, each at its end, on one sheet."""
    link, pred = SimLink(sim, name="sheet"), PredictorLink(predictor, name="sheet")
    images = []
    try:
        for seed in seeds:
            play_policy_round(link, pred, task, seed, link.time_limit(task))
            images.append(link.render_top(200))
    finally:
        link.close()
        pred.close()
    save_png(path, tile(images, columns=4))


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
    scratch_frames: int = 6000,
    scratch_epochs: int = 4,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the demo; returns its figures."""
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
                           agents=agents, out=rounds_file, progress=progress)  # fmt: skip
        video = os.path.join(out, "demo.mp4")
        record_video(stack.simulator, stack.predictor, task, seed, video)
        sheet = os.path.join(out, "trajectories.png")
        trajectories(stack.simulator, stack.predictor, task, [seed + i for i in range(8)], sheet)
    if "success_rate" in summary:
        low, high = summary["success_ci95"]
        score = (f"success {summary['success_rate'] * 100:.1f}% (95% CI {low * 100:.1f}-{high * 100:.1f}%) over "
                 f"{summary['rounds']} rounds, teacher {summary['teacher_success_rate'] * 100:.1f}%")  # fmt: skip
    else:
        score = (f"{summary['disks_eaten']} disks in {summary['rounds']} rounds, teacher "
                 f"{summary['teacher_disks_eaten']} on the same seeds")  # fmt: skip
    print(f"{task}: {score}; {summary['frames_per_s']:.0f} simulator frames/s with {agents} lock-step agents sharing "
          "one predictor", flush=True)  # fmt: skip
    print(f"video: {video}\ntrajectories: {sheet}\ntook {time.perf_counter() - started:.0f} s", flush=True)
    return {**summary, "model": model, "video": video, "trajectories": sheet}
