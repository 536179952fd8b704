"""Active learning, the paper's Algorithm 1 (with the sign the original code used).

    for each iteration:
        the agent acts; for each frame it computes the entropy H of the network's output
        if H > beta:   ask the teacher, perform its action, add (frame, action) to the data set
        else:          perform the network's argmax
        fine-tune the network from its current weights on the aggregated data (original + all active)
        hot-swap the new model into the running predictor, evaluate, and add a point to the curve

Baselines, chosen with `strategy`: `random` queries with the probability entropy would have queried
at (its running query rate in this iteration), and `dagger` labels every visited state while the
agent keeps acting with its own argmax. Training runs as a `prediction-server train --init` process;
every output lives in the run directory, and a rerun continues after the last finished iteration.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from agent_client.evaluate import evaluate
from agent_client.links import PredictorLink, SimLink, require_same_world
from agent_client.plots import plot_lines, write_csv
from protocol.atomicfile import atomic_write
from protocol.dataset import DatasetWriter, read_manifest

STRATEGIES = ("entropy", "random", "dagger")


@dataclass
class ActiveConfig:
    """One active-learning run."""

    task: str
    data: str  # the original demonstration data set
    run_dir: str
    beta: float = 0.9
    iterations: int = 5
    frames_per_iteration: int = 2000
    strategy: str = "entropy"
    teacher: str = "memory"
    seed: int = 0
    eval_rounds: int = 100
    eval_agents: int = 4
    epochs: int = 3
    test: str | None = None
    train_args: tuple[str, ...] = ()


def should_query(strategy: str, entropy: float, beta: float, rng: np.random.Generator, rate: float) -> bool:
    """The gate: ask the teacher for this frame? (`rate`: entropy's query rate so far, for `random`.)"""
    if strategy == "entropy":
        return entropy > beta
    if strategy == "random":
        return bool(rng.random() < rate)
    if strategy == "dagger":
        return True
    raise ValueError(f"strategy {strategy!r} is not one of {STRATEGIES}")


def act_and_query(
    sim: SimLink, predictor: PredictorLink, writer: DatasetWriter, cfg: ActiveConfig, iteration: int, progress: bool
) -> dict[str, float]:
    """The agent acts for `frames_per_iteration` frames; queried frames go into `writer`."""
    rng = np.random.default_rng([cfg.seed, iteration])
    visited = queried = above_beta = episode = 0
    bar = tqdm(total=cfg.frames_per_iteration, desc=f"iteration {iteration} acting", unit="frame", disable=not progress)
    while visited < cfg.frames_per_iteration:
        round_seed = cfg.seed * 1_000_000 + iteration * 10_000 + episode
        frame, info = sim.reset(cfg.task, round_seed, teacher=cfg.teacher, label=True)
        step = 0
        while visited < cfg.frames_per_iteration:
            prediction = predictor.predict(frame)
            entropy = prediction["entropy"]
            visited += 1
            above_beta += entropy > cfg.beta
            if should_query(cfg.strategy, entropy, cfg.beta, rng, above_beta / visited):
                label = info["teacher_action"]
                writer.add(frame, sim.actions.index(label), task=cfg.task, source=_source(cfg.strategy),
                           seed=round_seed, episode=round_seed, step=step)  # fmt: skip
                queried += 1
                # entropy and random perform the teacher's action; DAgger keeps the agent's own
                action = prediction["action"] if cfg.strategy == "dagger" else label
            else:
                action = prediction["action"]
            frame, _, terminated, truncated, info = sim.step(action)
            step += 1
            bar.update(1)
            if terminated or truncated:
                break
        writer.maybe_flush()
        episode += 1
    bar.close()
    writer.close()
    return {"visited": visited, "queried": queried, "entropy_rate": above_beta / max(visited, 1)}


def _source(strategy: str) -> str:
    return {"entropy": "active", "random": "random", "dagger": "dagger"}[strategy]


def fine_tune(data_dirs: list[str], init: str, out: str, cfg: ActiveConfig) -> dict[str, Any]:
    """`prediction-server train --init` on the aggregated data, as a separate process."""
    argv = [sys.executable, "-m", "prediction_server.cli", "train", "--init", init, "--out", out,
            "--epochs", str(cfg.epochs), "--seed", str(cfg.seed), "--quiet", *cfg.train_args]  # fmt: skip
    for directory in data_dirs:
        argv += ["--data", directory]
    if cfg.test:
        argv += ["--test", cfg.test]
    result = subprocess.run(argv, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"training failed (exit {result.returncode}): {result.stderr.strip()[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def run_active(cfg: ActiveConfig, sim: str, predictor: str, initial_model: str, progress: bool = True) -> list[dict]:
    """Algorithm 1 for `cfg.iterations` iterations; returns the curve (and writes it as CSV and PNG).

    The predictor must read models from `cfg.run_dir` (its `--models-dir`).
    """
    if cfg.strategy not in STRATEGIES:
        raise ValueError(f"strategy {cfg.strategy!r} is not one of {STRATEGIES}")
    os.makedirs(cfg.run_dir, exist_ok=True)
    state_path = os.path.join(cfg.run_dir, "state.json")
    state = json.loads(Path(state_path).read_text()) if os.path.exists(state_path) else {"curve": [], "model": None}
    if state["model"] is None:
        shutil.copy(initial_model, os.path.join(cfg.run_dir, "model-00.safetensors"))
        state["model"] = "model-00.safetensors"
    base_labels = read_manifest(cfg.data)["samples"]
    sim_link, pred_link = SimLink(sim, name="active"), PredictorLink(predictor, name="active")
    try:
        pred_link.load_model(state["model"])  # resume from the last finished iteration's model
        require_same_world(sim_link, pred_link.model_info())
        if not state["curve"]:
            state["curve"].append(_point(cfg, sim, predictor, pred_link, 0, base_labels, 0, progress))
            _save(state_path, state, cfg)
        for iteration in range(len(state["curve"]), cfg.iterations + 1):
            active_dir = os.path.join(cfg.run_dir, f"active-{iteration:02d}")
            if os.path.exists(active_dir):
                shutil.rmtree(active_dir)  # a half-finished iteration starts over
            writer = DatasetWriter(
                active_dir, action_names=sim_link.actions, frame_shape=sim_link.frame_shape, world=sim_link.world
            )
            acted = act_and_query(sim_link, pred_link, writer, cfg, iteration, progress)
            data_dirs = [cfg.data] + [os.path.join(cfg.run_dir, f"active-{i:02d}") for i in range(1, iteration + 1)]
            data_dirs = [d for d in data_dirs if read_manifest(d)["samples"] > 0]
            model_name = f"model-{iteration:02d}.safetensors"
            fine_tune(data_dirs, os.path.join(cfg.run_dir, state["model"]), os.path.join(cfg.run_dir, model_name), cfg)
            pred_link.load_model(model_name)  # hot swap: the agents keep their connections
            labels = base_labels + sum(read_manifest(d)["samples"] for d in data_dirs[1:])
            state["curve"].append(_point(cfg, sim, predictor, pred_link, iteration, labels, acted["queried"], progress,
                                         acted["entropy_rate"]))  # fmt: skip
            state["model"] = model_name
            _save(state_path, state, cfg)
    finally:
        sim_link.close()
        pred_link.close()
    return state["curve"]


def _point(cfg: ActiveConfig, sim: str, predictor: str, pred_link: PredictorLink, iteration: int, labels: int,
           queried: int, progress: bool, entropy_rate: float | None = None) -> dict[str, Any]:  # fmt: skip
    result = evaluate([sim], predictor, task=cfg.task, rounds=cfg.eval_rounds, seed=10_000_000 + cfg.seed,
                      agents=cfg.eval_agents, teacher=cfg.teacher, progress=progress)  # fmt: skip
    info = pred_link.model_info()
    return {
        "iteration": iteration,
        "labels": labels,
        "queried": queried,
        "query_rate": entropy_rate if entropy_rate is not None else "",
        "success_rate": result.get("success_rate", result.get("disks_per_round")),
        "test_error": info["training"].get("test_error", ""),
        "model_version": info["version"],
    }


def _save(path: str, state: dict, cfg: ActiveConfig) -> None:
    atomic_write(path, json.dumps(state, indent=1).encode())
    curve = state["curve"]
    write_csv(os.path.join(cfg.run_dir, "curve.csv"), curve)
    series = {"success": [row["success_rate"] for row in curve]}
    if all(isinstance(row["test_error"], int | float) for row in curve):
        series["test error"] = [row["test_error"] for row in curve]
    plot_lines(os.path.join(cfg.run_dir, "curve.png"), [row["labels"] for row in curve], series,
               "labels used", "rate", f"{cfg.task}: {cfg.strategy} (beta {cfg.beta})")  # fmt: skip
