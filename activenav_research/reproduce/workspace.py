"""The workspace of one scale: servers started on demand, every step cached and resumable, exported
without its bulky outputs."""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict
from typing import Any

from activenav_research.reproduce.scales import WING_NETWORKS, Scale
from agent_client.active import ActiveConfig, run_active
from agent_client.collect import collect
from agent_client.evaluate import evaluate
from agent_client.launcher import Stack, start_predictor, stop_process, train_model
from agent_client.links import PredictorLink
from agent_client.plots import write_csv
from agent_client.policy import ARGMAX, Policy
from agent_client.seeds import EVAL, TEST, TRAIN
from prediction_server.networks import recurrent
from protocol.atomicfile import atomic_write, remove_leftovers
from protocol.dataset import read_manifest


class StepMissing(RuntimeError):
    """A report-only run needs a step that has not been made yet."""


class Workspace:
    """The output directory of one scale: servers started on demand, and every finished step cached.

    A step's result records its output as `path`, relative to the workspace, so a workspace can be copied
    without its bulky outputs (data sets, models): `file(result)` re-makes a missing output when something
    needs it, and refuses to go on if the re-made data set or model is not the one the cached results used.
    """

    def __init__(self, root: str, scale: Scale, *, resume: bool = False, progress: bool = True,
                 report_only: bool = False, ray: str | None = None) -> None:  # fmt: skip
        self.root = os.path.abspath(root)
        # on a Ray cluster (`agent_client.ray_backend`): the servers are actors, the collections' and
        # evaluations' agents its tasks; the workspace is on a filesystem every node mounts
        self.ray_address = ray
        self._ray: Any = None
        self.report_only = report_only  # make nothing: a step not made yet is `StepMissing`
        self.scale = scale
        self.progress = progress
        self.state_path = os.path.join(self.root, "steps.json")
        state: dict[str, Any] = {"scale": asdict(scale), "steps": {}}
        if os.path.exists(self.state_path):
            with open(self.state_path) as fh:
                state = json.load(fh)
            if not resume:
                raise ValueError(f"{self.root} holds earlier runs; pass --resume to continue them or choose --out")
            if state["scale"]["name"] != scale.name:
                raise ValueError(f"{self.root} holds runs of another scale ({state['scale']['name']}); choose --out")
            if not report_only:
                remove_leftovers(self.root, recursive=True)  # of writes a kill interrupted
            state["scale"] = asdict(scale)  # each step records the settings it was made with (`step`)
        self.state = state
        self.used: list[str] = []
        self._makers: dict[str, Callable[[], dict[str, Any]]] = {}
        self._stack = ExitStack()
        self._sim: str | None = None
        self._predictor: str | None = None
        self._serving: str | None = None

    def __enter__(self) -> Workspace:
        os.makedirs(self.root, exist_ok=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    # -- servers -------------------------------------------------------------------------------------------
    @property
    def sim(self) -> str:
        """The simulator's address (two worker processes, started on first use)."""
        if self._sim is None:
            limits = [f"--time-limit={task}={frames}" for task, frames in self.scale.time_limits]
            if self.ray_address:
                self._sim = self.cluster.start_simulators(2, limits)[0]
            else:
                self._sim = self._stack.enter_context(Stack(None, workers=2, simulator_args=limits)).simulator
        return self._sim

    @property
    def cluster(self) -> Any:
        """The Ray cluster's servers (`ray_backend.Cluster`), joined on first use."""
        if self._ray is None:
            from agent_client.ray_backend import cluster

            self._ray = self._stack.enter_context(cluster(self.ray_address, simulators=0))
        return self._ray

    def _players(self, kind: str, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """`players=` for a collection (`episode`) or an evaluation (`round`) on the Ray cluster; none here."""
        if not self.ray_address:
            return {}
        self.sim  # noqa: B018 - the simulators start on first use
        return {"players": getattr(self.cluster, f"{kind}_players")(*args, **kwargs)}

    def predictor(self, model: str) -> str:
        """The predictor's address (reading models from the workspace), serving the model file `model`."""
        if self._predictor is None and self.ray_address:
            self._predictor = self.cluster.start_predictor(model, ["--import", WING_NETWORKS, "--model-control"],
                                                           models_dir=self.root)  # fmt: skip
            self._serving = model
        elif self._predictor is None:
            child = start_predictor(model, models_dir=self.root, extra=["--import", WING_NETWORKS])
            self._stack.callback(stop_process, child.process)
            self._predictor, self._serving = child.address, model
        if model != self._serving:
            link = PredictorLink(self._predictor, name="reproduce")
            try:
                link.load_model(os.path.relpath(model, self.root))
            finally:
                link.close()
            self._serving = model
        return self._predictor

    # -- steps ---------------------------------------------------------------------------------------------
    def step(self, name: str, make: Callable[[], dict[str, Any]], settings: dict[str, Any] | None = None,
             done: Callable[[dict[str, Any]], bool] | None = None) -> dict[str, Any]:  # fmt: skip
        """The cached result of step `name`, or `make()`'s (timed, then cached); `step` names it.

        `settings` (what else the step depends on) must match the cached step's, or it is a `ValueError`;
        `done(result)` false (an active-learning run asked for more iterations) makes it again.
        """
        self.used.append(name)
        self._makers[name] = make
        settings = json.loads(json.dumps(settings or {}))
        cached = self.state["steps"].get(name)
        if cached is not None and "settings" not in cached:
            cached["settings"] = settings  # made before steps recorded their settings
        if cached is not None and cached["settings"] != settings:
            raise ValueError(f"{name} was made with {cached.get('settings')}, this run asks for {settings}: "
                             "choose another --out")  # fmt: skip
        if cached is None or (done is not None and not done(cached["result"])):
            if self.report_only:
                raise StepMissing(name)
            self._make(name, settings)
        return {**self.state["steps"][name]["result"], "step": name}

    def _make(self, name: str, settings: dict[str, Any] | None = None) -> None:
        print(f"[{self.scale.name}] {name} ...", flush=True)
        started = time.perf_counter()
        result = self._makers[name]()
        if "path" in result:
            result["path"] = os.path.relpath(result["path"], self.root)
        seconds = round(time.perf_counter() - started, 1)
        old = self.state["steps"].get(name)
        if old is None or settings is not None:  # new, or made again (more iterations)
            wall = seconds + (old["wall_s"] if old else 0)
            self.state["steps"][name] = {"wall_s": round(wall, 1), "settings": settings or {}, "result": result}
        else:  # a missing output re-made: it must be the one the cached results were made from
            # (a model file's version hashes its metadata too, timings included, so a retrained model is
            # compared by what its training measured; the weights of a seeded training come out the same)
            for key in ("samples", "best_epoch", "val_error", "test_error"):
                if key in old["result"] and old["result"][key] != result.get(key):
                    raise ValueError(f"{name} re-made has {key} {result.get(key)}, the cached results used "
                                     f"{old['result'][key]}: start a fresh workspace")  # fmt: skip
            old["result"], old["remade_s"] = result, seconds
        atomic_write(self.state_path, json.dumps(self.state, indent=1).encode())

    def file(self, result: dict[str, Any]) -> str:
        """The absolute path of a step's output, re-made first if it is missing."""
        path = os.path.join(self.root, result["path"])
        if not os.path.exists(path):
            self._make(result["step"])
        return path

    def wall_s(self, names: list[str]) -> float:
        """The wall time the named steps took when they were made (each counted once)."""
        steps = self.state["steps"]
        return round(sum(steps[n]["wall_s"] for n in dict.fromkeys(names) if n in steps), 1)

    def path(self, *parts: str) -> str:
        """A path inside the workspace (its directory made)."""
        out = os.path.join(self.root, *parts)
        os.makedirs(os.path.dirname(out), exist_ok=True)
        return out

    def dataset(self, task: str, split: str, frames: int, keep: float = 1.0, teacher: str = "memory") -> dict:
        """A teacher data set: `train` from the training seeds, `test` from the test seeds."""
        first = {"train": TRAIN.start, "test": TEST.start}[split]
        name = f"{task}-{teacher}-{split}-{frames}" + (f"-keep{keep:g}" if keep < 1 else "")
        out = self.path("data", name)

        def make() -> dict[str, Any]:
            players = self._players("episode", task, first, {"teacher": teacher, "keep": keep})
            result = collect([self.sim], task=task, frames=frames, seed=first, out=out, teacher=teacher,
                             agents=self.scale.agents, resume=True, keep=keep, progress=self.progress,
                             **players)  # fmt: skip
            manifest = read_manifest(out)
            return {"path": out, "samples": manifest["samples"], "rounds": len(episodes(manifest)),
                    "teacher_successes": result["teacher_successes"]}  # fmt: skip

        return self.step(f"data:{name}", make)

    def model(self, name: str, data: list[dict], test: list[dict], epochs: int, network: str = "paper_cnn",
              seed: int = 0, init: dict | None = None, extra: tuple[str, ...] = (),
              recipe: dict[str, Any] | None = None) -> dict[str, Any]:  # fmt: skip
        """`network` trained from scratch (training seed `seed`) with `prediction-server train` on the data-set
        steps `data`; `init`, a model step, gives its starting weights (a recurrent network: its encoder),
        `extra` more flags and `recipe` recipe fields (docs/recipes.md)."""
        out = self.path("models", f"{name}.safetensors")

        def make() -> dict[str, Any]:
            # a recurrent network's frozen-encoder codes are kept in the workspace (not a setting: the same model)
            cache = self.path("cache", "codes") if recurrent(network) else None
            summary = train_model([self.file(d) for d in data], out, network=network, epochs=epochs, seed=seed,
                                  test=[self.file(t) for t in test], init=self.file(init) if init else None,
                                  extra=extra, progress=self.progress, code_cache=cache, recipe=recipe,
                                  imports=[WING_NETWORKS])  # fmt: skip
            return {"path": out, "samples": sum(d["samples"] for d in data), **summary}

        settings: dict[str, Any] = {"epochs": epochs, "network": network, "seed": seed}
        if init is not None or extra:  # the steps made before these existed keep their settings
            settings.update(init=None if init is None else init["version"], extra=list(extra))
        if recipe:
            settings["recipe"] = recipe
        return self.step(f"model:{name}", make, settings)

    def evaluation(self, name: str, task: str, model: dict, rounds: int, teacher_rounds: bool = True,
                   policy: Policy = ARGMAX) -> dict:  # fmt: skip
        """`rounds` rounds of the model step `model` on the evaluation seeds, the network acting by `policy`
        (the teacher on the same seeds)."""
        out = self.path("evals", f"{name}.jsonl")

        def make() -> dict[str, Any]:
            predictor = self.predictor(self.file(model))
            players = self._players("round", task, teacher="memory", teacher_rounds=teacher_rounds, policy=policy)
            summary = evaluate([self.sim], predictor, task=task, rounds=rounds, seed=EVAL.start,
                               agents=self.scale.agents, teacher_rounds=teacher_rounds, policy=policy, out=out,
                               resume=True, progress=self.progress, **players)  # fmt: skip
            return {"path": out, "model_version": model["version"], **summary}

        settings: dict[str, Any] = {"rounds": rounds, "teacher_rounds": teacher_rounds}
        if not policy.deterministic:  # argmax steps keep the settings they were cached with
            settings["policy"] = str(policy)
        return self.step(f"eval:{name}", make, settings)

    def active(self, name: str, task: str, model: dict, data: dict, test: dict, *, strategy: str, teacher: str,
               seed: int, budget: int, iterations: int, start: dict | None = None, epochs: int | None = None,
               train_args: tuple[str, ...] | None = None, params: dict[str, float] | None = None,
               rounds: int | None = None, beta: float | None = None) -> list[dict[str, Any]]:  # fmt: skip
        """An active-learning run from the model step `model` and the data-set step `data` (its directory
        `OUT/NAME`), resumable by iteration within a workspace; one whose models are gone starts over.
        `start`: the evaluation step of `model` on the curve's seeds, shared by runs from the same model;
        `params`: the strategy's (`active --param`); `rounds`: a curve point's and `beta` the entropy threshold
        (default the scale's)."""
        run_dir = os.path.join(self.root, name)
        fine_tune_epochs = self.scale.fine_tune_epochs if epochs is None else epochs
        fine_tune_args = self.scale.fine_tune_args if train_args is None else train_args
        curve_rounds = self.scale.curve_rounds if rounds is None else rounds
        beta = self.scale.beta if beta is None else beta

        def make() -> dict[str, Any]:
            s = self.scale
            if not run_resumable(run_dir):
                shutil.rmtree(run_dir, ignore_errors=True)  # a copied workspace without its models: start over
            cfg = ActiveConfig(task=task, data=self.file(data), run_dir=run_dir, beta=beta, iterations=iterations,
                               labels_per_iteration=budget, strategy=strategy, teacher=teacher, seed=seed,
                               eval_rounds=curve_rounds, agents=s.agents, epochs=fine_tune_epochs,
                               test=self.file(test), train_args=fine_tune_args,
                               params=tuple(sorted((params or {}).items())))  # fmt: skip
            first = self.file(model)
            predictor = self.predictor(first)
            self._serving = None  # the run swaps its own models in
            return {
                "curve": run_active(
                    cfg, self.sim, predictor, first, self.progress, models_dir=self.root, start_evaluation=start
                )
            }

        settings = {"beta": beta, "budget": budget, "strategy": strategy, "teacher": teacher, "seed": seed,
                    "eval_rounds": curve_rounds, "epochs": fine_tune_epochs,
                    "train_args": fine_tune_args}  # fmt: skip
        if params:  # the steps made before strategies took parameters keep their settings
            settings["params"] = dict(sorted(params.items()))
        return self.step(f"active:{name}", make, settings, done=lambda r: len(r["curve"]) > iterations)["curve"]

    def direct(self, task: str) -> dict[str, Any]:
        """Direct imitation of `task` at this scale: the steps of its training and test sets and its model."""
        s = self.scale
        train = self.dataset(task, "train", s.train_frames, s.keep)
        test = self.dataset(task, "test", s.test_frames)
        return {"train": train, "test": test, "model": self.model(f"{task}-direct", [train], [test], s.epochs)}


def run_resumable(run_dir: str) -> bool:
    """An active-learning run directory that is absent, or whose last model is there to continue from."""
    state = os.path.join(run_dir, "state.json")
    if not os.path.exists(state):
        return True
    with open(state) as fh:
        model = json.load(fh).get("model")
    return model is None or os.path.exists(os.path.join(run_dir, model))


def episodes(manifest: dict[str, Any]) -> set[int]:
    return {e for shard in manifest["shards"] for e in shard["episodes"]}


def markdown_table(rows: list[dict[str, Any]], columns: dict[str, str]) -> str:
    """A markdown table of `rows`, the keys of `columns` as cells and its values as headers."""
    lines = ["| " + " | ".join(columns.values()) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(row.get(k, "")) for k in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_outputs(ws: Workspace, exp: str, rows: list[dict[str, Any]], markdown: str, summary: dict[str, Any]) -> str:
    directory = os.path.join(ws.root, exp)
    os.makedirs(directory, exist_ok=True)
    write_csv(os.path.join(directory, f"{exp}.csv"), rows)
    summary = {"experiment": exp, "scale": ws.scale.name, "wall_s": ws.wall_s(ws.used), **summary}
    text = f"{markdown}\nWall time of the steps behind it: {summary['wall_s'] / 60:.1f} min ({ws.scale.name} scale).\n"
    atomic_write(os.path.join(directory, f"{exp}.md"), text.encode())
    atomic_write(os.path.join(directory, "summary.json"), json.dumps(summary, indent=1).encode())
    return directory


# -- the experiments ---------------------------------------------------------------------------------------


BULKY = ("data", "models", "cache")  # top-level directories re-made from their seeds and commands


def export_workspace(root: str, dest: str) -> list[str]:
    """Copy what a rerun needs to resume and what a reader wants (steps.json, the experiments' tables,
    curves and plots, per-round JSON lines, active-learning states) from workspace `root` to `dest`,
    leaving out data sets and model files; returns the files copied (relative paths)."""
    copied = []
    for directory, subdirs, files in os.walk(root):
        rel = os.path.relpath(directory, root)
        subdirs[:] = sorted(d for d in subdirs if not (rel == "." and d in BULKY) and not d.startswith("active-"))
        for name in sorted(files):
            if name.endswith((".safetensors", ".tmp")):
                continue
            source = os.path.join(directory, name)
            target = os.path.join(dest, rel, name)
            os.makedirs(os.path.dirname(target), exist_ok=True)
            shutil.copyfile(source, target)
            copied.append(os.path.normpath(os.path.join(rel, name)))
    return copied
