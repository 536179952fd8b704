"""The scales of the experiments (`quick`, `paper`), the recipes' rows, and the names they share."""

from __future__ import annotations

from dataclasses import dataclass, replace

import activenav_research.networks  # noqa: F401  (registers the wing's networks)
from agent_client.policy import Policy
from prediction_server.networks import recurrent

WING_NETWORKS = "activenav_research.networks"  # every training and predictor of a workspace imports it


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
class StrategiesScale:
    """The sizes of `strategies`, the table of query strategies against more demonstrations."""

    tasks: tuple[tuple[str, str], ...]  # (task, frame network): the task's best frame network
    base_frames: int  # every task's starting set (teacher frames kept with the scale's `keep`)
    budget: int  # labels per iteration, for every strategy and for the demonstrations
    iterations: int
    seeds: int  # run seeds per cell (the demonstrations: their rounds' and their training's seed)
    curve_rounds: int  # paired evaluation rounds per point
    test_frames: int  # the held-out set of the test error
    heads: int = 5  # the starting network's members (the `ensemble` strategy's committee)
    dropout: float = 0.3  # and its dropout rate (`bald`'s masks); every strategy starts from that model
    # the strategies compared (each beside more demonstrations); None: every one `active` ships (`TABLE`)
    strategies: tuple[str, ...] | None = None
    calibration_frames: int = 2_000  # frames the starting model plays to set the thresholds (`calibrate`)
    query_rate: float = 0.2  # the share of those frames each thresholded strategy queries (`calibrate`)


STRATEGY_TASKS = (("follow_line", "paper_cnn"), ("reach_flag", "rgb_cnn"), ("reach_correct_object", "rgb_cnn"),
                  ("eat_disks", "rgb_cnn"))  # fmt: skip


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
    strategies: StrategiesScale | None = None  # `strategies`' sizes (None: the experiment is not at this scale)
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
        strategies=StrategiesScale(
            STRATEGY_TASKS, base_frames=500, budget=150, iterations=2, seeds=3, curve_rounds=30, test_frames=1_000
        ),  # ~85 min on 2 cores: 96 runs of two iterations (RESULTS.md, the strategies section)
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
        # both measures (success, disks), the server's scores and the demonstrations, end to end (each strategy
        # has its own test)
        strategies=StrategiesScale(
            (("follow_line", "paper_cnn"), ("eat_disks", "rgb_cnn")),
            base_frames=60,
            budget=12,
            iterations=1,
            seeds=1,
            curve_rounds=2,
            test_frames=60,
            heads=2,
            strategies=("bald",),
            calibration_frames=80,
        ),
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
EXPERIMENTS = ("table2", "table3", "fig8", "fig9", "search", "recipes", "strategies")
