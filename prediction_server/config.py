"""Training settings, importable without torch (the CLI takes its defaults from here)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

PRECISIONS = ("auto", "bf16", "fp32")  # what a user may ask for; `auto` resolves to one of the other two
BACKENDS = ("torch", "compile", "onnx", "int8")  # how a model runs: `backends`
DEVICES = ("auto", "cpu", "cuda", "cuda:N")  # auto: CUDA where present


def device_name(value: str) -> str:
    """A `--device` value, one of `DEVICES` (`cuda:N` with N a number); else a `ValueError` naming them."""
    head, _, index = value.partition(":")
    if value in DEVICES[:3] or (head == "cuda" and index.isdigit()):
        return value
    raise ValueError(f"device {value!r} is none of {', '.join(DEVICES)}")


RECURRENT = {"trainer": "recurrent"}  # a field that only the recurrent trainer reads (`train_recurrent`)


def _recurrent(default: object) -> Any:
    return field(default=default, metadata=RECURRENT)


@dataclass
class TrainConfig:
    """Everything a training run depends on.

    The fields of `COMMAND_LINE` are `prediction-server train`'s options; every other field but `data` and `out`
    is a recipe field (`prediction_server.recipe`, docs/recipes.md), set in a `--recipe FILE`. A field marked
    `RECURRENT` is read by the recurrent trainer alone: a frame network refuses it when it is not its default.
    """

    data: list[str]
    out: str
    network: str | None = None  # default: paper_cnn, or the --init model's network
    test: list[str] = field(default_factory=list)
    init: str | None = None
    epochs: int = 10
    batch_size: int = 64
    lr: float = 1e-3
    optimizer: str = "adam"
    schedule: str = "cosine"  # learning rate: "cosine" (decays to 0 over the epochs) or "constant"
    momentum: float = 0.0
    seed: int = 0
    val_split: float = 0.1
    precision: str = "auto"  # bf16 where the device runs it natively, else fp32 (`preprocess.resolve_precision`)
    threads: int | None = None
    weights_dtype: str = "float32"
    quiet: bool = False
    tensorboard: str | None = None  # directory for TensorBoard event files (needs the `tensorboard` extra)
    device: str = "auto"  # "cpu", "cuda", or "auto" (CUDA where present); under torchrun, one device per rank
    code_cache: str | None = _recurrent(
        None
    )  # a recurrent network's frozen-encoder codes per shard, kept and reused here
    aux_goal: float = _recurrent(
        0.0
    )  # a recurrent network: weight of the auxiliary target, the teacher's target (`goal`)
    encoder_only: bool = False  # take only the encoder from --init (a recurrent network: even of the same network)
    action_dropout: float = _recurrent(
        0.0
    )  # a network reading the previous action: chance it is hidden at a training frame
    unseen_weight: float = _recurrent(
        1.0
    )  # a recurrent network: loss weight of frames whose teacher's target is out of view
    steer_weight: float = _recurrent(
        1.0
    )  # a recurrent network: loss weight of frames where the teacher turns to a target in view
    steer_from_deg: float = _recurrent(0.0)  # and only where that target is at least this far off the heading (degrees)
    search_weight: float = _recurrent(1.0)  # a recurrent network: loss weight of frames where the teacher searches
    mirror: bool = False  # also learn every training round (a frame network: half its frames) mirrored left to right
    dagger_search_weight: float = _recurrent(
        1.0
    )  # a recurrent network: loss weight where the teacher searches, in DAgger rounds
    code_dropout: float = _recurrent(
        0.0
    )  # a recurrent network: chance each number of a frozen code is dropped in training
    memory: int | None = None  # a recurrent network: units of each GRU (default: the network's, 128)
    heads: int | None = None  # a new frame network: output layers on its hidden layer (default 1; `convnets`)
    dropout: float | None = None  # a new frame network: dropout rate before its output layer(s) (default 0)


# what `prediction-server train` takes on its command line; the rest is a recipe's (`--recipe FILE`)
COMMAND_LINE = ("data", "test", "network", "init", "out", "epochs", "batch_size", "lr", "seed", "precision", "device",
                "tensorboard", "quiet")  # fmt: skip
NOT_IN_RECIPES = ("data", "test", "out", "init")  # paths of one machine's run, given on the command line


def recipe_fields() -> dict[str, Any]:
    """The fields a recipe may set, each with its `dataclasses.Field`."""
    return {f.name: f for f in fields(TrainConfig) if f.name not in NOT_IN_RECIPES}


def recurrent_fields() -> tuple[str, ...]:
    """The fields only the recurrent trainer reads."""
    return tuple(f.name for f in fields(TrainConfig) if f.metadata.get("trainer") == "recurrent")
