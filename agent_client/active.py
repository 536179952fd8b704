"""Active learning, the paper's Algorithm 1 (with the sign the original code used).

    for each iteration:
        the agent acts; for each frame it computes the entropy H of the network's output
        if H > beta:   ask the teacher, perform its action, add (frame, action) to the data set
        else:          perform the network's argmax
        fine-tune the network from its current weights on the aggregated data (original + all active)
        hot-swap the new model into the running predictor, evaluate, and add a point to the curve

Every strategy gets the same label budget per iteration: the agents act until `labels_per_iteration`
frames were queried (or `max_frames_per_iteration` frames were visited, for a network that is never unsure).
The strategies (`agent_client.strategies`, a registry: docs/strategies.md) decide which frames are queried:
the paper's entropy; `random`, which queries with the probability entropy would have queried at (the
running fraction of visited frames above beta in this iteration); `dagger`, which labels every visited
state while the agent keeps acting with its own argmax (the one strategy for a recurrent model: its rounds'
every frame, in order, is what it trains on); `margin`; `ensemble` and `bald`, which read the prediction
server's uncertainty scores; `gated`; and those a user registers. Each iteration counts
its labels and its teacher interventions: a run of consecutive queried frames of one round counts once. K
agents act in lock-step (one `step_many` and one `predict_batch` per tick); their rounds' seeds come from
the active-learning range of `agent_client.seeds`, and the curve's evaluation rounds are the evaluation
range's first `eval_rounds` seeds, the same for every strategy, run seed and iteration (paired; each point's
rounds in `rounds-NN.jsonl`). Training runs as a `prediction-server train --init` process; every output lives
in the run directory (the curve as `curve.csv`, `curve.png`, `report.html` and TensorBoard scalars under
`tensorboard/`), and a rerun continues after the last finished iteration.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import closing, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from agent_client.evaluate import evaluate
from agent_client.launcher import train_model
from agent_client.links import Memory, PredictorLink, SimVecLink, require_same_world
from agent_client.lockstep import PredictorLost, goal_row, step_or_reconnect
from agent_client.plots import plot_lines, write_csv
from agent_client.report import Report, percent
from agent_client.seeds import EVAL, active_seed
from agent_client.strategies import STRATEGIES, Strategy, make_strategy
from protocol.atomicfile import atomic_write, remove_leftovers
from protocol.cli import command_line
from protocol.dataset import MANIFEST, DatasetWriter, read_manifest
from protocol.tbevents import write_scalars


@dataclass
class ActiveConfig:
    """One active-learning run (`seed`: the run seed, 0..99, which picks its acting rounds)."""

    task: str
    data: str  # the original demonstration data set
    run_dir: str
    beta: float = 0.9
    iterations: int = 5
    labels_per_iteration: int = 500
    max_frames_per_iteration: int | None = None  # default: 20 x labels_per_iteration
    strategy: str = "entropy"
    teacher: str = "memory"
    seed: int = 0
    eval_rounds: int = 100
    agents: int = 16
    epochs: int = 3
    test: str | None = None
    train_args: tuple[str, ...] = ()
    params: tuple[tuple[str, float], ...] = ()  # the strategy's parameters (`--param NAME=VALUE`)

    @property
    def frame_cap(self) -> int:
        """Most frames visited in one iteration."""
        return self.max_frames_per_iteration or 20 * self.labels_per_iteration


def act_and_query(
    sim: SimVecLink,
    predictor: PredictorLink,
    writer: DatasetWriter,
    cfg: ActiveConfig,
    iteration: int,
    progress: bool,
    strategy: Strategy | None = None,
) -> dict[str, float]:
    """`cfg.agents` agents act in lock-step until the label budget (or the frame cap) is reached; queried
    frames go into `writer`, each with the action performed (the teacher's where the strategy hands control
    to it, the network's with `dagger`; if `writer.taken`) and the teacher's target (if `writer.goals`).
    Returns frames visited, labels queried, teacher interventions and entropy's rate above beta. A recurrent
    model's memory is each agent's own and starts empty with each round (with `dagger`, every frame of a
    round is written in order: whole
    rounds, the last ones cut where the budget ends). `strategy`: an instance to ask instead of `cfg.strategy`'s."""
    if strategy is None:
        strategy = make_strategy(cfg.strategy, np.random.default_rng([cfg.seed, iteration]), cfg.beta,
                                 dict(cfg.params))  # fmt: skip
    n = cfg.agents
    episodes = itertools.count()
    seeds = [active_seed(cfg.seed, iteration, next(episodes)) for _ in range(n)]
    visited = queried = above_beta = interventions = 0
    asked = [False] * n  # whether each agent's previous frame of this round was queried
    budget, cap = cfg.labels_per_iteration, cfg.frame_cap
    bar = tqdm(total=budget, desc=f"iteration {iteration} querying", unit="label", disable=not progress)

    def start(indices: list[int] | None) -> tuple[np.ndarray, list[dict[str, Any]]]:
        chosen = list(range(n)) if indices is None else indices
        return sim.reset_many(cfg.task, [seeds[i] for i in chosen], indices=indices, teacher=cfg.teacher,
                              label=True, goal=writer.goals)  # fmt: skip

    def start_all() -> tuple[np.ndarray, list[dict[str, Any]], list[int]]:
        """Every agent's round (re)started: frames, infos (the teacher's labels and targets), steps played."""
        frames, infos = start(None)
        for i in range(n):
            strategy.round_started(i)
            asked[i] = False
        return frames.copy(), infos, [0] * n

    frames, infos, steps = start_all()
    memory: list[Memory | None] = [None] * n  # a recurrent model's state, each agent's own
    retried = False
    while queried < budget and visited < cap:
        try:
            predictions = predictor.predict_batch(frames, memory=memory, scores=strategy.request())
        except ConnectionError as exc:
            raise PredictorLost(str(exc)) from None
        actions: list[str | None] = [None] * n
        for i, prediction in enumerate(predictions):
            if queried >= budget or visited >= cap:
                break  # the budget is spent part-way through a tick: the other agents wait
            memory[i] = prediction["memory"]
            visited += 1
            above_beta += prediction["entropy"] > cfg.beta
            action, label = prediction["action"], infos[i]["teacher_action"]
            if strategy.query(i, prediction):
                if strategy.teacher_acts:
                    action = label
                interventions += not asked[i]
                asked[i] = True
                writer.add(frames[i], sim.actions.index(label), task=cfg.task, source=strategy.source,
                           seed=seeds[i], episode=seeds[i], step=steps[i],
                           goal=goal_row(infos[i].get("teacher_goal")) if writer.goals else None,
                           taken=sim.actions.index(action) if writer.taken else None)  # fmt: skip
                queried += 1
                bar.update(1)
            else:
                asked[i] = False
            actions[i] = action
        if queried >= budget or visited >= cap:
            break
        result = step_or_reconnect(sim, actions, retried)
        retried = result is None
        if result is None:  # new rounds start (what was queried stays: the rounds in flight end there)
            seeds = [active_seed(cfg.seed, iteration, next(episodes)) for _ in range(n)]
            frames, infos, steps = start_all()
            memory = [None] * n
            continue
        frames, _, terminated, truncated, stepped = result
        frames = frames.copy()
        restart = []
        for i in range(n):
            steps[i] += 1
            if terminated[i] or truncated[i]:
                seeds[i], steps[i], memory[i] = active_seed(cfg.seed, iteration, next(episodes)), 0, None
                restart.append(i)
                strategy.round_started(i)
                asked[i] = False
            else:
                infos[i] = stepped[i]
        if restart:
            new, new_infos = start(restart)
            for j, i in enumerate(restart):
                frames[i], infos[i] = new[j], new_infos[j]
        writer.maybe_flush()
    bar.close()
    writer.close()
    return {"visited": visited, "queried": queried, "interventions": interventions,
            "entropy_rate": above_beta / max(visited, 1)}  # fmt: skip


def fine_tune(data_dirs: list[str], init: str, out: str, cfg: ActiveConfig) -> dict[str, Any]:
    """`prediction-server train --init` on the aggregated data, as a separate process."""
    return train_model(data_dirs, out, init=init, epochs=cfg.epochs, seed=cfg.seed,
                       test=[cfg.test] if cfg.test else [], extra=cfg.train_args)  # fmt: skip


def run_active(
    cfg: ActiveConfig,
    sim: str,
    predictor: str,
    initial_model: str,
    progress: bool = True,
    models_dir: str | None = None,
    start_evaluation: dict[str, Any] | None = None,
) -> list[dict]:
    """Algorithm 1 for `cfg.iterations` iterations; returns the curve (and writes it as CSV and PNG).

    The predictor must read models from `models_dir` (its `--models-dir`; default `cfg.run_dir`), which holds
    the run directory. `start_evaluation`, the summary of `evaluate` for `initial_model` on the curve's seeds
    (`cfg.eval_rounds` rounds from the evaluation range's start, with the teacher), is the curve's first
    point when given (several runs from one model share it) instead of evaluating again. A rerun continues
    after the last finished iteration; a rerun whose configuration differs (other than in `iterations`) is a
    `ValueError`.
    """
    strategy = make_strategy(cfg.strategy, np.random.default_rng(0), cfg.beta, dict(cfg.params))  # checks it
    os.makedirs(cfg.run_dir, exist_ok=True)
    remove_leftovers(cfg.run_dir, recursive=True)  # of writes a kill interrupted
    state_path = os.path.join(cfg.run_dir, "state.json")
    state = json.loads(Path(state_path).read_text()) if os.path.exists(state_path) else {"curve": [], "model": None}
    settings = _settings(cfg)
    if state.get("config", settings) != settings:
        changed = sorted(k for k in settings if state["config"].get(k) != settings[k])
        raise ValueError(f"{cfg.run_dir} holds a run with other settings ({', '.join(changed)}); use another --out")
    state["config"] = settings
    if state["model"] is None:
        shutil.copy(initial_model, os.path.join(cfg.run_dir, "model-00.safetensors"))
        state["model"] = "model-00.safetensors"
    base = read_manifest(cfg.data)
    base_labels = base["samples"]

    def ref(name: str) -> str:  # a model of the run, as the predictor names it
        return os.path.relpath(os.path.join(cfg.run_dir, name), models_dir or cfg.run_dir)

    # connections are opened for each phase, not held across a fine-tune, which can outlast the servers' idle
    # timeout (a dropped session would end the run at the next iteration's first message)
    with _links(sim, predictor) as (sim_link, pred_link):
        pred_link.load_model(ref(state["model"]))  # resume from the last finished iteration's model
        info = pred_link.model_info()
        require_same_world(sim_link, info)
        if info.get("state_size") and not strategy.recurrent:
            suits = ", ".join(n for n, c in STRATEGIES.items() if c.recurrent)
            raise ValueError(
                f"{info['name']} is a recurrent network ({info['network']}), which trains on whole rounds: "
                f"{cfg.strategy} queries single frames; the strategies that label every frame of the rounds they "
                f"play suit it: {suits}"
            )
        if not state["curve"]:
            state["curve"].append(_point(cfg, sim, predictor, pred_link, 0, base_labels, 0, 0, progress,
                                         result=start_evaluation))  # fmt: skip
            _save(state_path, state, cfg)
    for iteration in range(len(state["curve"]), cfg.iterations + 1):
        started = time.perf_counter()
        active_dir = os.path.join(cfg.run_dir, f"active-{iteration:02d}")
        if os.path.exists(active_dir):
            shutil.rmtree(active_dir)  # a half-finished iteration starts over
        with _links(sim, predictor) as (sim_link, pred_link):
            # the actions performed, which a network reading its previous action trains on (not the labels where
            # the network drove), and the teacher's targets where the starting data has them (--aux-goal)
            writer = DatasetWriter(active_dir, action_names=sim_link.actions, frame_shape=sim_link.frame_shape,
                                   world=sim_link.world, goals=bool(base.get("goal")),
                                   taken=True)  # fmt: skip
            acted = act_and_query(sim_link, pred_link, writer, cfg, iteration, progress)
        data_dirs = [cfg.data] + [os.path.join(cfg.run_dir, f"active-{i:02d}") for i in range(1, iteration + 1)]
        # an iteration that queried nothing (a network sure of every frame it visited) wrote no data set
        data_dirs = [d for d in data_dirs if os.path.exists(os.path.join(d, MANIFEST))
                     and read_manifest(d)["samples"] > 0]  # fmt: skip
        model_name = f"model-{iteration:02d}.safetensors"
        fine_tune(data_dirs, os.path.join(cfg.run_dir, state["model"]), os.path.join(cfg.run_dir, model_name), cfg)
        labels = base_labels + sum(read_manifest(d)["samples"] for d in data_dirs[1:])
        with closing(PredictorLink(predictor, name="active")) as pred_link:
            pred_link.load_model(ref(model_name))  # hot swap: the server keeps serving its other connections
            state["curve"].append(_point(cfg, sim, predictor, pred_link, iteration, labels, acted["queried"],
                                         acted["visited"], progress, acted["entropy_rate"],
                                         interventions=acted["interventions"]))  # fmt: skip
        state["curve"][-1]["wall_s"] = round(time.perf_counter() - started, 1)  # acting, fine-tune, evaluation
        state["model"] = model_name
        _save(state_path, state, cfg)
    return state["curve"]


@contextmanager
def _links(sim: str, predictor: str) -> Iterator[tuple[SimVecLink, PredictorLink]]:
    """A simulator session and a predictor connection, both closed at the end."""
    with closing(SimVecLink(sim, name="active")) as sim_link, closing(PredictorLink(predictor, name="active")) as pred:
        yield sim_link, pred


def _settings(cfg: ActiveConfig) -> dict[str, Any]:
    """What makes two runs the same run (the iteration count may grow on a rerun)."""
    settings = asdict(cfg)
    for key in ("iterations", "run_dir", "data", "test"):
        settings.pop(key)
    settings["train_args"] = list(cfg.train_args)
    settings["params"] = [list(p) for p in cfg.params]  # as JSON keeps it, to compare with a rerun's
    return settings


def _point(cfg: ActiveConfig, sim: str, predictor: str, pred_link: PredictorLink, iteration: int, labels: int,
           queried: int, visited: int, progress: bool, entropy_rate: float | None = None,
           result: dict[str, Any] | None = None, interventions: int = 0) -> dict[str, Any]:  # fmt: skip
    info = pred_link.model_info()  # first: the connection is idle while the evaluation below runs on its own
    # the teacher's rounds on the same seeds are played once, with the starting model's point
    rounds_file = ""
    if result is None:
        rounds_file = f"rounds-{iteration:02d}.jsonl"  # each round's outcome, for paired comparisons
        out = os.path.join(cfg.run_dir, rounds_file)
        if os.path.exists(out):
            os.remove(out)  # of an iteration that did not finish: its model is made again
        result = evaluate([sim], predictor, task=cfg.task, rounds=cfg.eval_rounds, seed=EVAL.start,
                          agents=cfg.agents, teacher=cfg.teacher, teacher_rounds=iteration == 0,
                          progress=progress, out=out)  # fmt: skip
    elif result["rounds"] != cfg.eval_rounds:
        raise ValueError(f"the starting evaluation has {result['rounds']} rounds, the curve {cfg.eval_rounds}")
    score = result.get("success_rate", result.get("disks_per_round"))
    teacher = result.get("teacher_success_rate", result.get("teacher_disks_eaten"))
    return {
        "iteration": iteration,
        "labels": labels,
        "queried": queried,
        "interventions": interventions,
        "visited": visited,
        "query_rate": entropy_rate if entropy_rate is not None else "",
        "success_rate": score,
        "success_ci95": result.get("success_ci95", ""),
        "teacher_success_rate": "" if teacher is None else teacher,
        "test_error": info["training"].get("test_error", ""),
        "model_version": info["version"],
        "rounds_file": rounds_file,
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
    board = os.path.join(cfg.run_dir, "tensorboard")
    for row in curve:  # one event file per iteration, written once (`tensorboard --logdir RUN/tensorboard`)
        if not os.path.exists(os.path.join(board, f"events.out.tfevents.{row['iteration']:04d}.activenav")):
            write_scalars(board, f"{row['iteration']:04d}", row["iteration"],
                          {f"active/{k}": row[k] for k in ("labels", "queried", "visited", "query_rate",
                                                           "success_rate", "test_error")})  # fmt: skip
    _report(cfg, state)


def _score(row: dict[str, Any]) -> str:
    """A curve point's success with its interval, or eat_disks' disks per round."""
    if isinstance(row["success_ci95"], list):
        return percent(row["success_rate"], row["success_ci95"])
    return f"{row['success_rate']:.2f} disks/round"


def _report(cfg: ActiveConfig, state: dict[str, Any]) -> str:
    """RUN/report.html: the curve as a table and a plot, the run's settings, and the command."""
    report = Report(f"ActiveNav active learning: {cfg.task}, {cfg.strategy}",
                    f"β {cfg.beta:g}, {cfg.labels_per_iteration} labels/iteration, run seed {cfg.seed}")  # fmt: skip
    rows = [
        {
            "iteration": row["iteration"],
            "labels": row["labels"],
            "queried": row["queried"],
            "interventions": row.get("interventions", ""),
            "frames visited": row["visited"],
            "entropy > β rate": percent(row["query_rate"]),
            "success (95 % CI)": _score(row),
            "test error": percent(row["test_error"]),
            "model": f"model-{row['iteration']:02d}.safetensors ({row['model_version']})",
        }
        for row in state["curve"]
    ]
    report.heading("Curve").table(rows).image(os.path.join(cfg.run_dir, "curve.png"), "success and test error "
                                              "against the labels used")  # fmt: skip
    report.link(os.path.join(cfg.run_dir, "curve.csv"), "the curve as CSV")
    report.heading("Settings").table([{"setting": k, "value": v} for k, v in state["config"].items()])
    report.paragraph(f"Starting data: {cfg.data}; test data: {cfg.test or '—'}. TensorBoard: tensorboard --logdir "
                     f"{os.path.join(cfg.run_dir, 'tensorboard')}")  # fmt: skip
    report.heading("Command").code([command_line()])
    return report.write(os.path.join(cfg.run_dir, "report.html"))
