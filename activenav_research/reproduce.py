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

Every step (a data set, a model, an evaluation, an active-learning run) is cached in `OUT/steps.json` with
its wall time once finished, and is itself resumable (collection and evaluation append, active learning
continues after its last iteration): a rerun with `--resume` does only what is missing. Experiments share
steps (fig8 and fig9 use table2's models and rounds). Seeds come from `agent_client.seeds` only.
`quick` runs everything end to end in small numbers; `paper` is the paper's protocol.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from typing import Any

from agent_client.active import STRATEGIES, ActiveConfig, run_active
from agent_client.collect import collect
from agent_client.evaluate import RoundRecord, evaluate, load_records, success_curve, summarise
from agent_client.launcher import Stack, start_predictor, stop_process, train_model
from agent_client.links import PredictorLink
from agent_client.plots import plot_bars, plot_lines, write_csv
from agent_client.policy import ARGMAX, Policy
from agent_client.report import Report, percent
from agent_client.seeds import EVAL, TEST, TRAIN
from agent_client.stats import mcnemar_p, ratio_interval, wilson_interval
from prediction_server.networks import NETWORKS, recurrent
from protocol.atomicfile import atomic_write, remove_leftovers
from protocol.dataset import read_manifest


@dataclass(frozen=True)
class Recipe:
    """A row of `recipes`: direct imitation of `task` as table2 (table3 for eat_disks) does it, but for the
    fields given: the teacher that demonstrates, the training frames as a multiple of the scale's, the
    probability a frame is kept (None: the scale's), the network, the training seed, the epochs as a multiple
    of the scale's, and the policy the network acts by (`agent_client.policy`). A recurrent network keeps every
    frame of its rounds (`keep` 1) and takes the table's model as its encoder (`prediction-server train
    --init`), or the model of the frame recipe `encoder` (e.g. `rgb_gru` on an `rgb_cnn` row's model)."""

    task: str
    teacher: str = "memory"
    frames_multiple: int = 1
    network: str = "paper_cnn"
    seed: int = 0
    policy: str = "argmax"
    keep: float | None = None
    dagger: int = 0  # then DAgger iterations of `Scale.recurrent_dagger_budget` labels (a recurrent network)
    encoder: Recipe | None = None  # a recurrent network's encoder: this frame recipe's model (None: the table's)
    epochs_multiple: int = 1  # its training's epochs as a multiple of the scale's

    def __post_init__(self) -> None:
        Policy.parse(self.policy)  # a ValueError naming it when it is not a policy
        if self.epochs_multiple < 1:
            raise ValueError(f"a recipe's epochs_multiple is at least 1, got {self.epochs_multiple}")
        if self.encoder is not None:
            if not self.recurrent:
                raise ValueError("a recipe's encoder is for a recurrent network")
            if self.encoder.recurrent or self.encoder.task != self.task or self.encoder != self.encoder.trained:
                raise ValueError(
                    f"the encoder of a {self.task} recipe is a frame recipe of that task, argmax, no DAgger"
                )
        if self.recurrent and self.keep != 1.0:
            raise ValueError(f"{self.network} trains on whole rounds: its recipe needs keep=1.0")
        if self.dagger and not self.recurrent:
            raise ValueError("a recipe's dagger iterations are for a recurrent network")

    @property
    def trained(self) -> Recipe:
        """The recipe whose model this one starts from (itself, without DAgger and with the argmax)."""
        return replace(self, dagger=0, policy="argmax")

    @property
    def recurrent(self) -> bool:
        """Whether its network carries a memory (and trains on whole rounds from the table's encoder)."""
        return recurrent(self.network)  # the network says so itself

    @property
    def retrains(self) -> bool:
        """Whether it trains a model of its own (else it plays the table's model)."""
        default = ("memory", 1, "paper_cnn", 0, None, 1)
        return (self.teacher, self.frames_multiple, self.network, self.seed, self.keep, self.epochs_multiple) != default

    @property
    def model_name(self) -> str:
        """Its model's step name (the table's model, `TASK-direct`, when it does not retrain)."""
        if not self.retrains:
            return f"{self.task}-direct"
        name = f"{self.task}-{self.teacher}-x{self.frames_multiple}"
        name += "" if self.network == "paper_cnn" else f"-{self.network}"
        name += "" if self.keep is None else f"-keep{self.keep:g}"
        name += f"-seed{self.seed}" if self.seed else ""
        name += f"-epochs-x{self.epochs_multiple}" if self.epochs_multiple != 1 else ""
        name += f"-on-{self.encoder.model_name.removeprefix(self.task + '-')}" if self.encoder else ""
        return name + (f"-dagger{self.dagger}" if self.dagger else "")

    @property
    def name(self) -> str:
        """Its evaluation's step name."""
        policy = Policy.parse(self.policy)
        suffix = "" if policy.deterministic else "-" + str(policy).replace(":", "-t")
        return self.model_name + suffix

    def describe(self, train_frames: int, train_rounds: int) -> str:
        """`paper_cnn, memory teacher, 20,007 frames (1,744 rounds); policy sample`, as the tables print it."""
        frozen = (
            f"the encoder of {self.encoder.network} x{self.encoder.frames_multiple}"
            if self.encoder
            else "the table's encoder"
        )
        network = f"{self.network} ({frozen}, frozen)" if self.recurrent else self.network
        kept = ", every frame of each round" if self.keep == 1.0 else ""
        text = f"{network}, {self.teacher} teacher, {train_frames:,} frames ({train_rounds:,} rounds{kept})"
        text += f", training seed {self.seed}" if self.seed else ""
        text += f", {self.epochs_multiple}x the epochs" if self.epochs_multiple != 1 else ""
        text += f", then {self.dagger} DAgger iterations (frames counted with its labels)" if self.dagger else ""
        return text + ("" if self.policy == "argmax" else f"; policy {self.policy}")


RCO_VISUAL_RGB = Recipe("reach_correct_object", teacher="visual", network="rgb_cnn", seed=1)  # quick's first row
RF_RGB = Recipe("reach_flag", network="rgb_cnn")  # reach_flag's colour network (96.4 % by argmax)
RCO_RGB_X2 = Recipe("reach_correct_object", frames_multiple=2, network="rgb_cnn")  # the shipped model's recipe
ED_RGB_X2 = Recipe("eat_disks", frames_multiple=2, network="rgb_cnn")  # eat_disks' colour network (74.1 % drawn)
# the same network on the visual teacher's labels, which follow from the frame: an encoder taught what it sees
ED_VISUAL_RGB_X2 = Recipe("eat_disks", teacher="visual", frames_multiple=2, network="rgb_cnn")


@dataclass(frozen=True)
class Scale:
    """The sizes of one scale of the experiments."""

    name: str
    train_frames: int  # direct imitation's training set, per task
    test_frames: int  # the held-out set for the test error (other seeds, every frame kept)
    keep: float  # a training frame is stored with this probability: more rounds for the same frames
    epochs: int  # training from scratch
    eval_rounds: int  # the tables' rows
    curve_rounds: int  # every point of a curve
    agents: int  # rounds in lock-step
    fig8_base_frames: int  # the small set Figure 8 starts from
    fig8_budget: int  # labels queried per iteration
    fig8_iterations: int
    fig8_seeds: int
    fig8_demonstration_seeds: int  # training seeds of fig8's `demonstrations` curve (the same data sets)
    search_budget: int
    search_iterations: int
    # `search` again with as many labels as table2's demonstrations ((task, teacher) runs of
    # `search_long_iterations` x `search_long_budget` labels): the last model plays the tables' rounds, against
    # table2's model and against the same count of more demonstrations (a `Recipe` with more frames)
    search_long: tuple[tuple[str, str], ...]
    search_long_budget: int
    search_long_iterations: int
    fine_tune_epochs: int
    fine_tune_args: tuple[str, ...]
    beta: float
    recurrent_epochs: int  # a recurrent recipe's training (its encoder frozen: the memory and outputs learn)
    recurrent_args: tuple[str, ...]
    recurrent_dagger_budget: int  # labels per DAgger iteration of a recurrent recipe (`Recipe.dagger`)
    recurrent_fine_tune_epochs: int
    sweep: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
    # (task, frames): the simulator's time limits where they are not the task's own, for every round played
    time_limits: tuple[tuple[str, int], ...] = ()
    # `recipes`: each row changes table2's (table3's) direct imitation in one or two ways (`Recipe`)
    recipes: tuple[Recipe, ...] = (
        Recipe("reach_correct_object", teacher="visual"),
        Recipe("reach_correct_object", network="rgb_cnn"),
        Recipe("reach_correct_object", frames_multiple=2, network="rgb_cnn"),  # the two that each helped, together
        Recipe("reach_flag", frames_multiple=2),
        Recipe("reach_flag", network="rgb_cnn"),
        Recipe("reach_flag", seed=1),  # table2's own recipe again: how much a retraining alone moves success
        # the network's own output drawn from instead of its argmax, on table2's (table3's) models
        Recipe("eat_disks", policy="sample"),
        Recipe("reach_correct_object", policy="sample"),
        Recipe("reach_flag", policy="sample"),
        Recipe("reach_correct_object", frames_multiple=2, network="rgb_cnn", policy="sample"),  # the shipped one
        Recipe("reach_flag", seed=1, policy="sample"),  # does the draw's gain survive a retraining?
        Recipe("reach_flag", network="rgb_cnn", policy="sample"),
        Recipe("eat_disks", frames_multiple=2, network="rgb_cnn", policy="sample"),
        Recipe("reach_correct_object", frames_multiple=2),  # separates the data's part from the colour's
        Recipe("reach_flag", seed=2),  # a third training of table2's recipe, acting by argmax and drawn
        Recipe("reach_flag", seed=2, policy="sample"),
        Recipe("reach_correct_object", frames_multiple=2, policy="sample"),  # search's long run compares with it
        # a memory: the table's network's encoder, frozen, and a GRU over every frame of about the same rounds
        Recipe("eat_disks", frames_multiple=10, network="paper_gru", keep=1.0),
        Recipe("eat_disks", frames_multiple=10, network="paper_gru", keep=1.0, policy="sample"),
        Recipe("reach_flag", frames_multiple=10, network="paper_gru", keep=1.0),
        Recipe("reach_flag", frames_multiple=10, network="paper_gru", keep=1.0, policy="sample"),
        # and its own rounds, every frame labelled by the teacher (DAgger, the aggregated set), from that model
        Recipe("eat_disks", frames_multiple=10, network="paper_gru", keep=1.0, dagger=3),
        # the control: paper_gru's layers, data and training without the memory (the GRU from zeros each frame)
        Recipe("eat_disks", frames_multiple=10, network="paper_gru_nomemory", keep=1.0),
        # reach_correct_object's search with a memory, on the encoder of its best frame network (the shipped one)
        Recipe("reach_correct_object", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RCO_RGB_X2),
        Recipe(
            "reach_correct_object", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RCO_RGB_X2, policy="sample"
        ),
        # and reach_flag's: a memory on its colour network's encoder
        Recipe("reach_flag", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RF_RGB),
        # how much a retraining moves the shipped reach_correct_object recipe (the same data, training seed 1)
        Recipe("reach_correct_object", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RCO_RGB_X2, seed=1),
        # eat_disks' memory on its colour network's encoder (twice the frames), as reach_correct_object's
        Recipe("eat_disks", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=ED_RGB_X2),
        # reach_flag's memory drawn from, and trained again (seeds 1, 2): is 97.7 % one lucky training?
        Recipe("reach_flag", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RF_RGB, policy="sample"),
        Recipe("reach_flag", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RF_RGB, seed=1),
        Recipe("reach_flag", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=RF_RGB, seed=2),
        # eat_disks' memory kept its best epoch at the last of 20 (still learning): three times the epochs
        Recipe("eat_disks", frames_multiple=10, network="rgb_gru", keep=1.0, encoder=ED_RGB_X2, epochs_multiple=3),
        # and on twice (800) and three times (1,200) the rounds, every frame
        Recipe("eat_disks", frames_multiple=20, network="rgb_gru", keep=1.0, encoder=ED_RGB_X2, epochs_multiple=3),
        Recipe("eat_disks", frames_multiple=30, network="rgb_gru", keep=1.0, encoder=ED_RGB_X2, epochs_multiple=3),
        # the 400-round memory three times over on one encoder, each trained on its own loss, acting by their mean
        Recipe("eat_disks", frames_multiple=10, network="rgb_gru_x3", keep=1.0, encoder=ED_RGB_X2, epochs_multiple=3),
        # the 800-round memory on an encoder trained on the visual teacher's labels (the memory still the memory
        # teacher's): what a frame shows taught by labels that follow from it, what it does not by the memory
        Recipe(
            "eat_disks", frames_multiple=20, network="rgb_gru", keep=1.0, encoder=ED_VISUAL_RGB_X2, epochs_multiple=3
        ),
    )


SCALES = {
    "paper": Scale(
        "paper",
        train_frames=20_000,
        test_frames=20_000,
        keep=0.1,
        epochs=10,
        eval_rounds=1_000,
        curve_rounds=200,
        agents=16,
        fig8_base_frames=500,
        fig8_budget=300,
        fig8_iterations=5,
        fig8_seeds=3,
        fig8_demonstration_seeds=2,
        search_budget=1_000,
        search_iterations=3,
        search_long=(("reach_correct_object", "visual"),),
        search_long_budget=4_000,
        search_long_iterations=5,
        fine_tune_epochs=3,
        fine_tune_args=("--lr", "3e-4"),
        beta=0.5,
        recurrent_epochs=20,
        recurrent_args=("--batch-size", "16"),
        recurrent_dagger_budget=20_000,
        recurrent_fine_tune_epochs=5,
    ),
    "quick": Scale(
        "quick",
        train_frames=240,
        test_frames=120,
        keep=0.5,
        epochs=1,
        eval_rounds=4,
        curve_rounds=4,
        agents=4,
        fig8_base_frames=120,
        fig8_budget=30,
        fig8_iterations=2,
        fig8_seeds=1,
        fig8_demonstration_seeds=1,
        search_budget=30,
        search_iterations=1,
        search_long=(("reach_correct_object", "visual"),),
        search_long_budget=240,
        search_long_iterations=1,
        fine_tune_epochs=1,
        fine_tune_args=(),
        beta=0.5,
        recurrent_epochs=2,
        recurrent_args=("--batch-size", "4"),
        recurrent_dagger_budget=120,
        recurrent_fine_tune_epochs=1,
        # a third of the tasks' own: an untrained network plays every round to the limit. Some of the teacher's
        # rounds end there too (reach_flag's four quick evaluation rounds take it 106-201 frames): quick
        # numbers say that the steps run, not what they measure
        time_limits=(("reach_flag", 150), ("reach_correct_object", 170), ("follow_line", 85), ("eat_disks", 170)),
        # every change at once (every path runs), a row that only changes the policy on eat_disks, and memories
        recipes=(
            replace(RCO_VISUAL_RGB, policy="sample"),
            Recipe("eat_disks", policy="sample"),
            Recipe("reach_flag", frames_multiple=2, network="paper_gru", keep=1.0, dagger=1),
            # a memory on another row's encoder: the first row's model (its trained recipe)
            Recipe("reach_correct_object", network="rgb_gru", keep=1.0, encoder=RCO_VISUAL_RGB),
        ),
    ),
}

# The paper's figures (its own 3-D simulator), and this project's goals for our world
PAPER = {
    "reach_flag": {"success": 0.962, "test_error": 0.0248, "teacher": None, "goal": 0.98},
    "reach_correct_object": {"success": 0.531, "test_error": 0.0406, "teacher": 0.802, "goal": 0.85},
    "follow_line": {"success": 0.407, "test_error": 0.0086, "teacher": None, "goal": 0.90},
    "eat_disks": {"disks": 1051, "teacher_disks": 1073, "ratio": 1051 / 1073, "test_error": 0.0170, "goal": 0.99},
}
TABLE2_TASKS = ("reach_flag", "reach_correct_object", "follow_line")
SEARCH_TASKS = ("reach_flag", "reach_correct_object")
DEMONSTRATIONS = "demonstrations"  # Figure 8's baseline without active learning: the labels as demonstrations
EXPERIMENTS = ("table2", "table3", "fig8", "fig9", "search", "recipes")


class StepMissing(RuntimeError):
    """A report-only run needs a step that has not been made yet."""


class Workspace:
    """The output directory of one scale: servers started on demand, and every finished step cached.

    A step's result records its output as `path`, relative to the workspace, so a workspace can be copied
    without its bulky outputs (data sets, models): `file(result)` re-makes a missing output when something
    needs it, and refuses to go on if the re-made data set or model is not the one the cached results used.
    """

    def __init__(self, root: str, scale: Scale, *, resume: bool = False, progress: bool = True,
                 report_only: bool = False) -> None:  # fmt: skip
        self.root = os.path.abspath(root)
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
            self._sim = self._stack.enter_context(Stack(None, workers=2, simulator_args=limits)).simulator
        return self._sim

    def predictor(self, model: str) -> str:
        """The predictor's address (reading models from the workspace), serving the model file `model`."""
        if self._predictor is None:
            child = start_predictor(model, models_dir=self.root)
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
            result = collect([self.sim], task=task, frames=frames, seed=first, out=out, teacher=teacher,
                             agents=self.scale.agents, resume=True, keep=keep, progress=self.progress)  # fmt: skip
            manifest = read_manifest(out)
            return {"path": out, "samples": manifest["samples"], "rounds": len(_episodes(manifest)),
                    "teacher_successes": result["teacher_successes"]}  # fmt: skip

        return self.step(f"data:{name}", make)

    def model(self, name: str, data: list[dict], test: list[dict], epochs: int, network: str = "paper_cnn",
              seed: int = 0, init: dict | None = None, extra: tuple[str, ...] = ()) -> dict[str, Any]:  # fmt: skip
        """`network` trained from scratch (training seed `seed`) with `prediction-server train` on the data-set
        steps `data`; `init`, a model step, gives its starting weights (a recurrent network: its encoder), and
        `extra` more flags."""
        out = self.path("models", f"{name}.safetensors")

        def make() -> dict[str, Any]:
            # a recurrent network's frozen-encoder codes are kept in the workspace (not a setting: the same model)
            cache = self.path("cache", "codes") if recurrent(network) else None
            summary = train_model([self.file(d) for d in data], out, network=network, epochs=epochs, seed=seed,
                                  test=[self.file(t) for t in test], init=self.file(init) if init else None,
                                  extra=extra, progress=self.progress, code_cache=cache)  # fmt: skip
            return {"path": out, "samples": sum(d["samples"] for d in data), **summary}

        settings: dict[str, Any] = {"epochs": epochs, "network": network, "seed": seed}
        if init is not None or extra:  # the steps made before these existed keep their settings
            settings.update(init=None if init is None else init["version"], extra=list(extra))
        return self.step(f"model:{name}", make, settings)

    def evaluation(self, name: str, task: str, model: dict, rounds: int, teacher_rounds: bool = True,
                   policy: Policy = ARGMAX) -> dict:  # fmt: skip
        """`rounds` rounds of the model step `model` on the evaluation seeds, the network acting by `policy`
        (the teacher on the same seeds)."""
        out = self.path("evals", f"{name}.jsonl")

        def make() -> dict[str, Any]:
            summary = evaluate([self.sim], self.predictor(self.file(model)), task=task, rounds=rounds,
                               seed=EVAL.start, agents=self.scale.agents, teacher_rounds=teacher_rounds,
                               policy=policy, out=out, resume=True, progress=self.progress)  # fmt: skip
            return {"path": out, "model_version": model["version"], **summary}

        settings: dict[str, Any] = {"rounds": rounds, "teacher_rounds": teacher_rounds}
        if not policy.deterministic:  # argmax steps keep the settings they were cached with
            settings["policy"] = str(policy)
        return self.step(f"eval:{name}", make, settings)

    def active(self, name: str, task: str, model: dict, data: dict, test: dict, *, strategy: str, teacher: str,
               seed: int, budget: int, iterations: int, start: dict | None = None, epochs: int | None = None,
               train_args: tuple[str, ...] | None = None) -> list[dict[str, Any]]:  # fmt: skip
        """An active-learning run from the model step `model` and the data-set step `data` (its directory
        `OUT/NAME`), resumable by iteration within a workspace; one whose models are gone starts over.
        `start`: the evaluation step of `model` on the curve's seeds, shared by runs from the same model."""
        run_dir = os.path.join(self.root, name)
        fine_tune_epochs = self.scale.fine_tune_epochs if epochs is None else epochs
        fine_tune_args = self.scale.fine_tune_args if train_args is None else train_args

        def make() -> dict[str, Any]:
            s = self.scale
            if not _run_resumable(run_dir):
                shutil.rmtree(run_dir, ignore_errors=True)  # a copied workspace without its models: start over
            cfg = ActiveConfig(task=task, data=self.file(data), run_dir=run_dir, beta=s.beta, iterations=iterations,
                               labels_per_iteration=budget, strategy=strategy, teacher=teacher, seed=seed,
                               eval_rounds=s.curve_rounds, agents=s.agents, epochs=fine_tune_epochs,
                               test=self.file(test), train_args=fine_tune_args)  # fmt: skip
            first = self.file(model)
            predictor = self.predictor(first)
            self._serving = None  # the run swaps its own models in
            return {
                "curve": run_active(
                    cfg, self.sim, predictor, first, self.progress, models_dir=self.root, start_evaluation=start
                )
            }

        s = self.scale
        settings = {"beta": s.beta, "budget": budget, "strategy": strategy, "teacher": teacher, "seed": seed,
                    "eval_rounds": s.curve_rounds, "epochs": fine_tune_epochs,
                    "train_args": fine_tune_args}  # fmt: skip
        return self.step(f"active:{name}", make, settings, done=lambda r: len(r["curve"]) > iterations)["curve"]

    def direct(self, task: str) -> dict[str, Any]:
        """Direct imitation of `task` at this scale: the steps of its training and test sets and its model."""
        s = self.scale
        train = self.dataset(task, "train", s.train_frames, s.keep)
        test = self.dataset(task, "test", s.test_frames)
        return {"train": train, "test": test, "model": self.model(f"{task}-direct", [train], [test], s.epochs)}


def _run_resumable(run_dir: str) -> bool:
    """An active-learning run directory that is absent, or whose last model is there to continue from."""
    state = os.path.join(run_dir, "state.json")
    if not os.path.exists(state):
        return True
    with open(state) as fh:
        model = json.load(fh).get("model")
    return model is None or os.path.exists(os.path.join(run_dir, model))


def _episodes(manifest: dict[str, Any]) -> set[int]:
    return {e for shard in manifest["shards"] for e in shard["episodes"]}


def markdown_table(rows: list[dict[str, Any]], columns: dict[str, str]) -> str:
    """A markdown table of `rows`, the keys of `columns` as cells and its values as headers."""
    lines = ["| " + " | ".join(columns.values()) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(row.get(k, "")) for k in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _write(ws: Workspace, exp: str, rows: list[dict[str, Any]], markdown: str, summary: dict[str, Any]) -> str:
    directory = os.path.join(ws.root, exp)
    os.makedirs(directory, exist_ok=True)
    write_csv(os.path.join(directory, f"{exp}.csv"), rows)
    summary = {"experiment": exp, "scale": ws.scale.name, "wall_s": ws.wall_s(ws.used), **summary}
    text = f"{markdown}\nWall time of the steps behind it: {summary['wall_s'] / 60:.1f} min ({ws.scale.name} scale).\n"
    atomic_write(os.path.join(directory, f"{exp}.md"), text.encode())
    atomic_write(os.path.join(directory, "summary.json"), json.dumps(summary, indent=1).encode())
    return directory


# -- the experiments ---------------------------------------------------------------------------------------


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
    directory = _write(ws, "table2", rows, md, {"rows": rows})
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
    directory = _write(ws, "table3", [row], md, {"rows": [row]})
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
    directory = _write(ws, "fig9", rows, md, {"rows": rows, "time_limit": e["time_limit"]})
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


def pooled(curves: list[list[dict[str, Any]]], rounds: int) -> list[dict[str, Any]]:
    """Curves of several run seeds, point by point: mean labels and test error, success pooled over every
    seed's rounds with a Wilson interval (a model shared by several runs counted once), and the seeds'
    range."""
    rows = []
    for points in zip(*curves, strict=False):
        # the same model (every run's shared starting point) is one model's rounds, not len(points) models'
        distinct = list({p["model_version"]: p for p in points}.values())
        wins = sum(round(p["success_rate"] * rounds) for p in distinct)
        n = rounds * len(distinct)
        low, high = wilson_interval(wins, n)
        errors = [p["test_error"] for p in points if isinstance(p["test_error"], int | float)]
        rows.append(
            {
                "iteration": points[0]["iteration"],
                "labels": sum(p["labels"] for p in points) / len(points),
                "labels_queried": sum(p["labels"] - curves[0][0]["labels"] for p in points) / len(points),
                "success": wins / n,
                "ci_low": low,
                "ci_high": high,
                "success_min": min(p["success_rate"] for p in points),
                "success_max": max(p["success_rate"] for p in points),
                "test_error": sum(errors) / len(errors) if errors else "",
                "seeds": len(points),
                "query_rate": sum(p["query_rate"] or 0 for p in points) / len(points),
            }
        )
    return rows


def fig8(ws: Workspace) -> dict[str, Any]:
    """Active learning on follow_line: entropy against random and DAgger at equal label budgets."""
    s, task = ws.scale, "follow_line"
    base_data = ws.dataset(task, "train", s.fig8_base_frames, s.keep)
    full = ws.direct(task)
    base = ws.model(f"{task}-base-{s.fig8_base_frames}", [base_data], [full["test"]], s.epochs)
    start = ws.evaluation(f"{task}-base-{s.fig8_base_frames}", task, base, s.curve_rounds)  # every run's point 0
    full_eval = ws.evaluation(f"{task}-direct", task, full["model"], s.eval_rounds)
    # full-data direct imitation on the curve's seeds: the first curve_rounds rounds of table2's evaluation
    full_curve = summarise(load_records(ws.file(full_eval))[: s.curve_rounds], task, True, full_eval["time_limit"])
    rows, series, bands, xs, errors = [], {}, {}, {}, {}
    curves: dict[str, list[list[dict[str, Any]]]] = {strategy: [] for strategy in STRATEGIES}
    missing = []
    for seed in range(s.fig8_seeds):  # seed by seed: a run stopped part-way has whole comparisons so far
        for strategy in STRATEGIES:
            try:
                curves[strategy].append(ws.active(f"fig8/{strategy}-seed{seed}", task, base, base_data,
                                                  full["test"], strategy=strategy, teacher="memory", seed=seed,
                                                  budget=s.fig8_budget, iterations=s.fig8_iterations,
                                                  start=start))  # fmt: skip
            except StepMissing as exc:  # report-only: the runs finished so far
                missing.append(str(exc.args[0]))
    if not all(curves.values()):
        raise StepMissing(f"fig8 needs at least one finished run of every strategy; missing {missing}")
    try:
        curves[DEMONSTRATIONS] = [_more_demonstrations(ws, task, base, start, full["test"], seed)
                                  for seed in range(s.fig8_demonstration_seeds)]  # fmt: skip
    except StepMissing as exc:
        missing.append(str(exc.args[0]))
    for strategy in curves:
        for row in pooled(curves[strategy], s.curve_rounds):
            rows.append({"strategy": strategy, **row})
        mine = [r for r in rows if r["strategy"] == strategy]
        xs[strategy] = [r["labels_queried"] for r in mine]
        series[strategy] = [r["success"] for r in mine]
        bands[strategy] = ([r["ci_low"] for r in mine], [r["ci_high"] for r in mine])
        errors[strategy] = [r["test_error"] for r in mine]
    levels = {f"direct imitation, {full['model']['samples']} frames": full_curve["success_rate"],
              "teacher": start["teacher_success_rate"]}  # fmt: skip
    shown = [
        {
            **r,
            "lq": f"{r['labels_queried']:.0f}",
            "sr": percent(r["success"]),
            "ci": f"{percent(r['ci_low'])}–{percent(r['ci_high'])}",
            "rng": f"{percent(r['success_min'])}–{percent(r['success_max'])}",
            "err": percent(r["test_error"]) if r["test_error"] != "" else "—",
            "qr": "—" if r["strategy"] == DEMONSTRATIONS else f"{r['query_rate']:.3f}",
        }
        for r in rows
    ]
    md = (
        "# Figure 8: active learning on follow_line\n\n"
        f"Starting model: paper_cnn on {base_data['samples']} teacher frames; "
        f"{s.fig8_budget} labels per iteration for every strategy, β = {s.beta}, run seeds "
        f"{ {k: len(v) for k, v in curves.items()} } of {s.fig8_seeds}, {s.curve_rounds} paired evaluation rounds "
        "per point. Full-data direct imitation "
        f"({full['model']['samples']} frames) on the same rounds: {percent(full_curve['success_rate'])}. "
        f"The paper: 40.7 % before active learning, higher after (a plot only). `{DEMONSTRATIONS}`: no active "
        "learning, paper_cnn trained from scratch as the starting model was on the memory "
        "teacher's demonstrations from the same training seeds, as many more frames as the strategies' labels "
        "(whole rounds, so a few more); its run seeds are training seeds on the same data sets.\n\n"
        + markdown_table(
            shown,
            {
                "strategy": "strategy",
                "iteration": "iteration",
                "lq": "labels queried",
                "sr": "success (pooled)",
                "ci": "95 % CI",
                "rng": "seeds' range",
                "err": "test error",
                "qr": "entropy > β rate",
            },
        )
    )
    summary = {
        "rows": rows,
        "full_data_success": full_curve["success_rate"],
        "base_frames": s.fig8_base_frames,
        "teacher_success": start["teacher_success_rate"],
        "seeds": {k: len(v) for k, v in curves.items()},
        "missing_runs": missing,
    }
    directory = _write(ws, "fig8", rows, md, summary)
    plot_lines(
        os.path.join(directory, "fig8.png"),
        [],
        series,
        "labels queried",
        "success rate",
        "Figure 8: follow_line\n(run seeds "
        + ", ".join(f"{k} {len(v)}" for k, v in curves.items())
        + f";\n{s.curve_rounds} rounds a point)",
        bands=bands,
        xs=xs,
        levels=levels,
    )
    if all(isinstance(v, int | float) for ys in errors.values() for v in ys):
        plot_lines(
            os.path.join(directory, "fig8-test-error.png"),
            [],
            errors,
            "labels queried",
            "test error",
            "Figure 8: follow_line, test error",
            xs=xs,
        )
    return summary


def _more_demonstrations(ws: Workspace, task: str, base: dict, start: dict, test: dict,
                         seed: int) -> list[dict[str, Any]]:  # fmt: skip
    """Figure 8's baseline that spends the labels on demonstrations instead: for each iteration, the model
    trained from scratch (training seed `seed`) on the starting set's frames plus as many more as the
    strategies queried so far, on the curve's rounds; a curve as `run_active` writes one (point 0 is the
    starting model's)."""
    s = ws.scale
    curve = [{"iteration": 0, "labels": base["samples"], "success_rate": start["success_rate"],
              "model_version": base["version"], "test_error": base["test_error"], "query_rate": ""}]  # fmt: skip
    for k in range(1, s.fig8_iterations + 1):
        frames = base["samples"] + k * s.fig8_budget  # at least this many more than the starting set's
        data = ws.dataset(task, "train", frames, s.keep)
        name = f"{task}-base-{frames}" + (f"-seed{seed}" if seed else "")
        model = ws.model(name, [data], [test], s.epochs, seed=seed)
        e = ws.evaluation(name, task, model, s.curve_rounds, teacher_rounds=False)
        point = {"labels": model["samples"], "model_version": model["version"], "test_error": model["test_error"]}
        curve.append({"iteration": k, "success_rate": e["success_rate"], "query_rate": "", **point})
    return curve


def search(ws: Workspace) -> dict[str, Any]:
    """Active learning on the search tasks, queries answered by the memory and by the visual teacher; then
    the `Scale.search_long` runs, with as many labels as table2's demonstrations."""
    s = ws.scale
    rows, gains, long_rows = [], [], []
    for task in SEARCH_TASKS:
        d = ws.direct(task)
        series, bands, xs = {}, {}, {}
        runs = [(teacher, False) for teacher in ("memory", "visual")]
        runs += [(teacher, True) for t, teacher in s.search_long if t == task]
        for teacher, long in runs:
            name, budget, iterations = _search_run(ws, task, teacher, long)
            curve = ws.active(name, task, d["model"], d["train"], d["test"], strategy="entropy", teacher=teacher,
                              seed=0, budget=budget, iterations=iterations)  # fmt: skip
            if long:
                long_rows.append(_search_long(ws, task, teacher, d, name, curve))
            mine = [{"task": task, "teacher": teacher, "budget": budget, **r} for r in pooled([curve], s.curve_rounds)]
            rows += mine
            label = f"{teacher}, {budget:,} labels a step" if long else teacher
            xs[label] = [r["labels_queried"] for r in mine]
            series[label] = [r["success"] for r in mine]
            bands[label] = ([r["ci_low"] for r in mine], [r["ci_high"] for r in mine])
            gains.append(
                {
                    "task": task,
                    "teacher": teacher,
                    "budget": budget,
                    "start": mine[0]["success"],
                    "end": mine[-1]["success"],
                    "gain": mine[-1]["success"] - mine[0]["success"],
                    "labels_queried": mine[-1]["labels_queried"],
                    "end_ci": f"{percent(mine[-1]['ci_low'])}–{percent(mine[-1]['ci_high'])}",
                }
            )
        directory = os.path.join(ws.root, "search")
        os.makedirs(directory, exist_ok=True)
        plot_lines(
            os.path.join(directory, f"search-{task}.png"),
            [],
            series,
            "labels queried",
            "success rate",
            f"{task}: active learning, memory vs visual teacher\n({s.curve_rounds} rounds per point)",
            bands=bands,
            xs=xs,
        )
    shown = [
        {
            **g,
            "s": percent(g["start"]),
            "e": percent(g["end"]),
            "g": f"{100 * g['gain']:+.1f} points",
            "lq": f"{g['labels_queried']:,.0f}",
            "b": f"{g['budget']:,}",
        }
        for g in gains
    ]
    md = (
        f"# Active learning on the search tasks: memory vs visual teacher\n\nEntropy queries (β = {s.beta}) from "
        f"the table2 model, {s.search_iterations} iterations of {s.search_budget} labels with each teacher "
        f"answering; {s.curve_rounds} paired evaluation rounds per point. The paper: active learning failed with "
        "the memory teacher; it proposed a visual teacher.\n\n"
        + markdown_table(
            shown,
            {
                "task": "task",
                "teacher": "teacher answering",
                "b": "labels per iteration",
                "s": "direct imitation",
                "e": "after",
                "end_ci": "95 % CI",
                "g": "gain",
                "lq": "labels queried",
            },
        )
    )
    if long_rows:
        md += (
            f"\n## As many labels as table2's demonstrations\n\n{s.search_long_iterations} iterations of "
            f"{s.search_long_budget:,} labels; the last model plays table2's {s.eval_rounds} evaluation rounds (the "
            "network only), against table2's model and against paper_cnn trained as table2's but on more of the "
            "memory teacher's demonstrations, as many more as active learning queried labels (the two ways to "
            "spend the same labels); then both models acting by a draw from their output (`--policy sample`). "
            "Won / lost: rounds on the same seeds; p: exact McNemar.\n\n"
            + markdown_table(
                [_shown_long(r) for r in long_rows],
                {
                    "task": "task",
                    "teacher": "teacher answering",
                    "lq": "labels queried",
                    "ours": "after (95 % CI)",
                    "base": "table2's model",
                    "vs_base": "gain",
                    "more": "more demonstrations instead",
                    "vs_more": "active learning against them",
                    "drawn": "all drawn",
                    "err": "test error: ours / table2 / more",
                },
            )
        )
    _write(ws, "search", rows, md, {"rows": rows, "gains": gains, "long": long_rows})
    return {"rows": rows, "gains": gains, "long": long_rows}


def _search_run(ws: Workspace, task: str, teacher: str, long: bool) -> tuple[str, int, int]:
    """A `search` run's name (its directory under the workspace), labels per iteration and iterations: the
    first runs', or with `long` the `Scale.search_long` run's (named by its labels in all)."""
    s = ws.scale
    if not long:
        return f"search/{task}-{teacher}", s.search_budget, s.search_iterations
    labels = s.search_long_budget * s.search_long_iterations
    return f"search/{task}-{teacher}-{labels}", s.search_long_budget, s.search_long_iterations


def _search_long(ws: Workspace, task: str, teacher: str, d: dict, name: str, curve: list[dict]) -> dict[str, Any]:
    """The `Scale.search_long` run `name` of `task` answered by `teacher` (its `curve`, from the direct-imitation
    steps `d`): its last model on table2's evaluation rounds (the network only), compared (`_against_base`)
    with table2's model (`table2_`) and with the model trained on as many more demonstrations (`more_`), then
    acting by a draw from its output against those two drawn (`drawn_`, `more_drawn_`)."""
    s = ws.scale
    labels = s.search_long_budget * s.search_long_iterations
    if labels % s.train_frames:
        raise ValueError(f"search_long's {labels} labels are not a multiple of the {s.train_frames} training frames")
    last = curve[-1]
    final = {"path": os.path.join(name, f"model-{last['iteration']:02d}.safetensors"), "step": f"active:{name}",
             "version": last["model_version"]}  # fmt: skip
    evaluation = f"{name.replace('/', '-')}-final"
    ours = ws.evaluation(evaluation, task, final, s.eval_rounds, teacher_rounds=False)
    more = Recipe(task, frames_multiple=1 + labels // s.train_frames)
    more_train = ws.dataset(task, "train", s.train_frames * more.frames_multiple, s.keep, more.teacher)
    more_model = ws.model(more.model_name, [more_train], [d["test"]], s.epochs, more.network, more.seed)
    drawn = Policy.parse("sample")
    table_drawn, more_drawn = Recipe(task, policy="sample"), Recipe(task, frames_multiple=more.frames_multiple,
                                                                    policy="sample")  # fmt: skip
    ours_drawn = ws.evaluation(f"{evaluation}-{drawn}", task, final, s.eval_rounds, teacher_rounds=False, policy=drawn)
    pairs = {
        "table2_": (ours, ws.evaluation(f"{task}-direct", task, d["model"], s.eval_rounds)),
        "more_": (ours, ws.evaluation(more.name, task, more_model, s.eval_rounds, teacher_rounds=False)),
        "drawn_": (
            ours_drawn,
            ws.evaluation(table_drawn.name, task, d["model"], s.eval_rounds, teacher_rounds=False, policy=drawn),
        ),
        "more_drawn_": (
            ours_drawn,
            ws.evaluation(more_drawn.name, task, more_model, s.eval_rounds, teacher_rounds=False, policy=drawn),
        ),
    }
    row = {"task": task, "teacher": teacher, "labels_queried": last["labels"] - curve[0]["labels"],
           "rounds": ours["rounds"], "more_frames": more_model["samples"], "test_error": last["test_error"],
           "table2_test_error": d["model"]["test_error"], "more_test_error": more_model["test_error"],
           "model_version": last["model_version"]}  # fmt: skip
    records = {ours["step"]: load_records(ws.file(ours)), ours_drawn["step"]: load_records(ws.file(ours_drawn))}
    for prefix, (mine, theirs) in pairs.items():
        compared = _against_base(mine, theirs, records[mine["step"]], load_records(ws.file(theirs)))
        row.update({prefix + key: value for key, value in compared.items()})
    return row


def _shown_long(r: dict[str, Any]) -> dict[str, Any]:
    """A `_search_long` row as its markdown table shows it."""

    def score(prefix: str) -> str:
        return f"{percent(r[prefix + 'score'])} ({percent(r[prefix + 'ci_low'])}–{percent(r[prefix + 'ci_high'])})"

    def gain(prefix: str) -> str:
        won, lost, p = r[prefix + "won"], r[prefix + "lost"], r[prefix + "p_value"]
        return f"{100 * r[prefix + 'gain']:+.1f} points (+{won} −{lost} rounds, p {p:.2g})"

    return {
        **r,
        "lq": f"{r['labels_queried']:,}",
        "ours": score("table2_"),
        "base": percent(r["table2_base_score"]),
        "vs_base": gain("table2_"),
        "more": f"{percent(r['more_base_score'])} ({r['more_frames']:,} frames)",
        "vs_more": gain("more_"),
        "drawn": f"{score('drawn_')}: {gain('drawn_')} against table2's {percent(r['drawn_base_score'])}, "
        f"{gain('more_drawn_')} against more demonstrations' {percent(r['more_drawn_base_score'])}",
        "err": f"{percent(r['test_error'])} / {percent(r['table2_test_error'])} / {percent(r['more_test_error'])}",
    }


def _against_base(e: dict[str, Any], base: dict[str, Any], mine: list[RoundRecord],
                  theirs: list[RoundRecord]) -> dict[str, Any]:  # fmt: skip
    """A recipe's evaluation step `e` against its table's `base` (their rounds `mine` and `theirs`, as the
    caller read them): `score` with its 95 % interval (`ci_low`, `ci_high`), `base_score` and `gain`, and for
    a success task the rounds the recipe `won` and `lost` against the base on the same seeds with the exact
    McNemar `p_value`.

    The score is the success rate (Wilson), or for eat_disks the disks eaten as a fraction of the teacher's
    on the same seeds (the base evaluation's teacher rounds; a bootstrap over the paired rounds).
    """
    if "success_rate" in e:
        low, high = e["success_ci95"]
        won_by = {r.seed: r.success for r in mine}
        base_won = {r.seed: r.success for r in theirs}
        both = won_by.keys() & base_won.keys()
        won = sum(won_by[s] and not base_won[s] for s in both)
        lost = sum(base_won[s] and not won_by[s] for s in both)
        score, base_score, paired = e["success_rate"], base["success_rate"], (won, lost, mcnemar_p(won, lost))
    else:
        net = {r.round: r.score for r in mine}
        teacher = {r.round: r.teacher_score or 0 for r in theirs}
        rounds = sorted(net)
        if set(rounds) - set(teacher):
            raise ValueError(f"{e['step']} has rounds the teacher did not play in {base['step']}")
        pairs = [net[r] for r in rounds], [teacher[r] for r in rounds]
        total = sum(pairs[1])
        low, high = ratio_interval(*pairs)
        score = sum(pairs[0]) / total if total else 0.0
        base_score = base["disks_eaten"] / base["teacher_disks_eaten"] if base["teacher_disks_eaten"] else 0.0
        paired = (None, None, None)
    return {"score": score, "ci_low": low, "ci_high": high, "base_score": base_score, "gain": score - base_score,
            **dict(zip(("won", "lost", "p_value"), paired, strict=True))}  # fmt: skip


def by_teacher_length(mine: list[RoundRecord], theirs: list[RoundRecord], time_limit: int) -> list[dict[str, Any]]:
    """The network's successes in `mine` grouped by how long the teacher took on the same seed (its rounds in
    `theirs`): under a third of the time limit, a third to a half, a half or more, and the seeds it failed;
    each group's `rounds` and `successes` (rounds of seeds the teacher did not play are left out)."""
    cuts = [0, time_limit // 3, time_limit // 2, time_limit + 1]
    teacher = {r.seed: r.teacher_frames if r.teacher_success else None for r in theirs}
    names = ("under 1/3 of the limit", "1/3 to 1/2", "1/2 or more")
    groups = [(name, lambda f, a=a, b=b: f is not None and a <= f < b)
              for name, (a, b) in zip(names, itertools.pairwise(cuts), strict=True)]  # fmt: skip
    groups.append(("teacher failed", lambda f: f is None))
    out = []
    for name, member in groups:
        seeds = [r for r in mine if r.seed in teacher and member(teacher[r.seed])]
        out.append({"group": name, "rounds": len(seeds), "successes": sum(r.success for r in seeds)})
    return out


def _dagger(ws: Workspace, recipe: Recipe, model: dict, train: dict, test: dict) -> dict[str, Any]:
    """`recipe.dagger` DAgger iterations from the model step `model` (its data-set step `train`): the network
    plays rounds of its own, the teacher labels every frame, and the model is fine-tuned on the aggregated set
    (`Scale.recurrent_fine_tune_epochs`, `Scale.recurrent_args`). The last model, as a model step's fields."""
    s = ws.scale
    name = f"recipes/{recipe.model_name}"
    curve = ws.active(name, recipe.task, model, train, test, strategy="dagger", teacher=recipe.teacher,
                      seed=recipe.seed, budget=s.recurrent_dagger_budget, iterations=recipe.dagger,
                      epochs=s.recurrent_fine_tune_epochs, train_args=s.recurrent_args)  # fmt: skip
    last = curve[-1]
    return {"path": os.path.join(name, f"model-{last['iteration']:02d}.safetensors"), "step": f"active:{name}",
            "version": last["model_version"], "samples": last["labels"], "test_error": last["test_error"],
            "curve": curve}  # fmt: skip


def _recipe_model(ws: Workspace, recipe: Recipe, direct: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The training set and trained model of a recipe that retrains (DAgger apart); `direct` is the table's."""
    s = ws.scale
    keep = s.keep if recipe.keep is None else recipe.keep
    train = ws.dataset(recipe.task, "train", s.train_frames * recipe.frames_multiple, keep, recipe.teacher)
    epochs, init, extra = s.epochs * recipe.epochs_multiple, None, ()
    if recipe.recurrent:  # its encoder is the table's model's, or its encoder recipe's
        encoder = direct["model"] if recipe.encoder is None else _recipe_model(ws, recipe.encoder, direct)[1]
        epochs, init, extra = s.recurrent_epochs * recipe.epochs_multiple, encoder, s.recurrent_args
    model = ws.model(recipe.trained.model_name, [train], [direct["test"]], epochs, recipe.network, recipe.seed,
                     init=init, extra=extra)  # fmt: skip
    return train, model


def recipes(ws: Workspace) -> dict[str, Any]:
    """Table 2's (Table 3's) direct imitation with one or two changes per row (`Scale.recipes`), against the
    table's own row: the same epochs, test set and evaluation rounds. The visual teacher's labels follow from
    the frame alone; twice the frames come from twice the rounds; a drawing policy plays the table's model."""
    s = ws.scale
    rows, done, missing, lengths = [], [], [], []
    for recipe in s.recipes:
        task = recipe.task
        table = "table3" if task == "eat_disks" else "table2"
        try:
            d = ws.direct(task)
            base = ws.evaluation(f"{task}-direct", task, d["model"], s.eval_rounds)
            train = d["train"]
            model = d["model"]
            if recipe.retrains:
                train, model = _recipe_model(ws, recipe, d)
                if recipe.dagger:
                    model = _dagger(ws, recipe, model, train, d["test"])
            e = ws.evaluation(recipe.name, task, model, s.eval_rounds, teacher_rounds=False,
                              policy=Policy.parse(recipe.policy))  # fmt: skip
        except StepMissing:  # report-only: the rows finished so far
            missing.append(recipe.name)
            continue
        mine, theirs = load_records(ws.file(e)), load_records(ws.file(base))
        compared = _against_base(e, base, mine, theirs)
        done.append(recipe)
        if "success_rate" in e:  # where its failures are, beside the table's model's (once a task)
            limit = base["time_limit"]
            if not any(row["task"] == task for row in lengths):
                lengths.append({"task": task, "model": f"{table}'s model", "time_limit": limit,
                                "groups": by_teacher_length(theirs, theirs, limit)})  # fmt: skip
            groups = by_teacher_length(mine, theirs, limit)
            described = recipe.describe(model["samples"], train["rounds"])
            lengths.append({"task": task, "model": described, "time_limit": limit, "groups": groups})
        rows.append(
            {
                **asdict(recipe),
                # the encoder recipe by its model's name, as the model's step is called (empty: the table's)
                "encoder": recipe.encoder.model_name if recipe.encoder else "",
                "table": table,
                "measure": "success" if "success_rate" in e else "disks / teacher's",
                "train_frames": model["samples"],
                "train_rounds": train["rounds"],
                **compared,
                "disks_per_round": e.get("disks_per_round"),
                "test_error": model["test_error"],
                "base_test_error": d["model"]["test_error"],
                "rounds": e["rounds"],
                "goal": PAPER[task]["goal"],
                "model_version": model["version"],
            }
        )
    if not rows:
        raise StepMissing(f"recipes has no finished row yet; missing {missing}")
    shown = [
        {
            **r,
            "recipe": recipe.describe(r["train_frames"], r["train_rounds"]),
            "ours": f"{percent(r['score'])} ({percent(r['ci_low'])}–{percent(r['ci_high'])})",
            "base": f"{percent(r['base_score'])} ({r['table']})",
            "g": f"{100 * r['gain']:+.1f} points"
            + ("" if r["won"] is None else f" (+{r['won']} −{r['lost']} rounds, p {r['p_value']:.2g})"),
            "err": f"{percent(r['test_error'])} ({r['table']} {percent(r['base_test_error'])})",
            "goal_": f"≥ {percent(r['goal'])}",
        }
        for recipe, r in zip(done, rows, strict=True)
    ]
    md = (
        "# Recipes: direct imitation with one change\n\n"
        f"{s.epochs} epochs from scratch, the table row's test set (the memory teacher's labels) and its "
        f"{s.eval_rounds} evaluation rounds; each row changes table2's (table3's) paper_cnn on 1x the memory "
        "teacher's frames, training seed 0, argmax policy: the teacher, the number of frames, the network, the "
        "seed, or the policy (a row that changes only the policy plays the table's own model). A recurrent "
        f"network ({', '.join(n for n in NETWORKS if recurrent(n))}; paper_gru_nomemory has no memory, a control) "
        "keeps every frame of its "
        "rounds and takes the table's model as its encoder (or the row's named encoder recipe's model), frozen; "
        f"its memory and outputs train {s.recurrent_epochs} epochs "
        f"({' '.join(s.recurrent_args)}; rounds a step), its test error is per frame over whole test rounds. "
        "The measure is "
        "success, or for eat_disks the disks eaten as a fraction of the memory teacher's on the same seeds "
        "(its interval a bootstrap over the paired rounds). A success row's gain names the rounds it won and lost "
        "against the table's on the same seeds, with the exact McNemar p-value of that split.\n\n"
        + markdown_table(
            shown,
            {
                "task": "task",
                "recipe": "training set and policy",
                "measure": "measure",
                "ours": "ours (95 % CI)",
                "base": "the table's",
                "g": "gain",
                "err": "test error",
                "goal_": "goal",
            },
        )
        + (f"\nNot run yet: {', '.join(missing)}.\n" if missing else "")
    )
    if lengths:
        lengths.sort(key=lambda r: r["task"])  # stable: each task's rows in the recipes' order, its table's first
        cells = [
            {"task": r["task"], "model": r["model"], "limit": r["time_limit"]}
            | {g["group"]: f"{g['successes']} / {g['rounds']}" for g in r["groups"]}
            for r in lengths
        ]
        columns = {"task": "task", "model": "model and policy", "limit": "time limit"}
        for i, group in enumerate(g["group"] for g in lengths[0]["groups"]):  # groups no task has rounds in go
            if any(r["groups"][i]["rounds"] for r in lengths):
                columns[group] = f"teacher: {group}"
        md += (
            "\n## Where the failures are\n\nSuccesses / rounds, the rounds grouped by how many frames the memory "
            "teacher took on the same seed (from the table's evaluation): a network that sees one frame cannot "
            "know where it has already looked, and the teacher's long rounds are its long searches.\n\n"
            + markdown_table(cells, columns)
        )
    directory = _write(ws, "recipes", rows, md, {"rows": rows, "missing": missing, "by_teacher_length": lengths})

    def label(r: dict[str, Any]) -> str:
        encoder = f" on {r['encoder'].removeprefix(r['task'] + '-')}" if r["encoder"] else ""
        dagger = f", DAgger {r['dagger']}" if r["dagger"] else ""
        return (f"{r['task']}: {r['network']}{encoder}, {r['teacher']}, {r['frames_multiple']}x, seed {r['seed']}, "
                f"{r['policy']}{dagger}")  # fmt: skip

    labels = [label(r) for r in rows]
    plot_bars(
        os.path.join(directory, "recipes.png"),
        labels,
        {"recipe": [r["score"] for r in rows], "table2 / table3": [r["base_score"] for r in rows]},
        "success rate (eat_disks: disks / teacher's)",
        f"Recipes against the tables' rows ({s.eval_rounds} rounds each)",
        errors={"recipe": ([r["ci_low"] for r in rows], [r["ci_high"] for r in rows])},
    )
    return {"rows": rows}


RUNNERS: dict[str, Callable[[Workspace], dict[str, Any]]] = {
    "table2": table2,
    "table3": table3,
    "fig8": fig8,
    "fig9": fig9,
    "search": search,
    "recipes": recipes,
}


def reproduce(experiments: list[str], *, scale: str, out: str, resume: bool, progress: bool = True,
              report_only: bool = False) -> dict[str, Any]:  # fmt: skip
    """Run the named experiments (in the order given) in the workspace `out`; returns their summaries.
    `report_only`: make nothing, write the outputs from the steps finished so far (fig8: the runs finished)."""
    unknown = [e for e in experiments if e not in RUNNERS]
    if unknown or scale not in SCALES:
        raise ValueError(
            f"unknown experiment {unknown} or scale {scale!r}: experiments are {list(EXPERIMENTS)} "
            f"(or all), scales {list(SCALES)}"
        )
    results = {}
    with Workspace(out, SCALES[scale], resume=resume or report_only, progress=progress,
                   report_only=report_only) as ws:  # fmt: skip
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
