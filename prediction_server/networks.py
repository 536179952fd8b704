"""The networks, by name. Each declares its preprocessing and its hyperparameters; a model file names one.

| name | input | layers |
|---|---|---|
| `paper_cnn` | 1×90×120 luminance | Table 1 of the paper: conv 20@7×9, pool 2, conv 50@5×5, pool 2, conv 70@4×5, |
| | | pool 2 (tanh after each pooling, as the original code), fc 500 + ReLU, 3 outputs |
| `rgb_cnn` | 3×90×120 RGB | the same layers on colour |
| `small_cnn` | 1×90×120 luminance | conv 16@5×5 stride 2, conv 32@3×3/2, conv 32@3×3/2 (ReLU), fc 128, 3 outputs |
| | | (the three frame networks take `heads`, K output layers, and `dropout` before them: `convnets`) |
| `paper_gru` | 1×90×120 luminance + state | `paper_cnn`'s encoder (frozen), the `gru` memory (128), a linear head |
| `rgb_gru` | 3×90×120 RGB + state | the same on colour |
| `rgb_gru_track` | 3×90×120 RGB + state | `rgb_gru` beside the `action_gru` tracker of the teacher's target |

The recurrent ones are composed of parts (`prediction_server.recurrent`): their encoder's parameters are named
as `paper_cnn`'s (`features.*`, `head.1.*`), so a trained frame network gives them their encoder
(`prediction-server train --init`). More networks register themselves with `register_network` from a module
named by `--import` (the research wing's ablations among them; docs/networks.md).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from prediction_server.convnets import ConvNet, PaperCNN, SmallCNN
from prediction_server.recurrent import GOAL_OUTPUTS, RecurrentNet, compose, mean_policy

__all__ = ["GOAL_OUTPUTS", "ConvNet", "PaperCNN", "RecurrentNet", "SmallCNN", "compose", "mean_policy"]

# The teacher never goes backward, so the networks choose among three actions (the paper's order).
DEFAULT_ACTIONS = ("turn_left", "turn_right", "forward")


def autocast_parts(module: nn.Module) -> list[nn.Module]:
    """The parts of `module` that inference runs under autocast: a recurrent network's encoder as its part
    says (its memory and outputs run in fp32), all of any other network."""
    if not isinstance(module, RecurrentNet):
        return [module]
    return module.encoder_part.autocast(module)


def feeds_argmax(module: nn.Module) -> bool:
    """Whether a network's state ends with its own last argmax, which a part reads as the action taken: right
    only where the agent acts by argmax."""
    return bool(getattr(module, "reads_action", False))


def state_size(module: nn.Module) -> int:
    """How many numbers of state a network carries from frame to frame (0: it sees one frame only)."""
    return int(getattr(module, "state_size", 0))


@dataclass(frozen=True)
class NetworkSpec:
    """How to build a network and what it expects."""

    name: str
    build: Callable[..., nn.Module]
    preprocessing: str
    channels: int
    defaults: dict[str, Any]
    module: str = "prediction_server.networks"  # the module that registered it (`--import` brings it back)


NETWORKS: dict[str, NetworkSpec] = {}  # by name: `register_network` fills it


def register_network(name: str, build: Callable[..., nn.Module], *, preprocessing: str = "luminance",
                     defaults: dict[str, Any] | None = None, replace: bool = False) -> NetworkSpec:  # fmt: skip
    """Register a network by name, so that `prediction-server train --network NAME` trains it, a model file
    naming it loads and `serve` serves it (the module imported with `--import MODULE`). The contract
    (docs/networks.md):

    - `build(channels=, height=, width=, outputs=, **defaults)` returns a fresh `nn.Module` whose
      `forward(x)` maps frames (N, channels, height, width) float32 (`preprocessing`'s output: "luminance",
      1 channel, or "rgb", 3, each in [0, 1]) to logits (N, outputs), in the model file's action order;
    - a network with a memory has `state_size` > 0, `forward(x, state)` → (logits, next state) with state
      (N, state_size) float32, zeros at a round's first frame, and trains on whole rounds from a frozen
      encoder (`RecurrentNet`'s `encode` and `sequence`);
    - `defaults` are its hyperparameters, recorded in every model file of it.

    The module that calls it is recorded in the network's model files (`module`): a file of a network that is
    not registered names the `--import` it needs.

    A name taken is a `ValueError` unless `replace`. Returns the spec."""
    if preprocessing not in CHANNELS:
        raise ValueError(f"preprocessing {preprocessing!r} is none of {sorted(CHANNELS)}")
    if name in NETWORKS and not replace:
        raise ValueError(f"network {name!r} is registered already; pass replace=True to replace it")
    caller = inspect.currentframe()
    module = caller.f_back.f_globals.get("__name__", "") if caller and caller.f_back else ""
    spec = NetworkSpec(name, build, preprocessing, CHANNELS[preprocessing], dict(defaults or {}), module)
    NETWORKS[name] = spec
    return spec


def recurrent(name: str | None) -> bool:
    """Whether the network `name` trains on whole rounds from a frozen encoder (`train_recurrent`): it says so
    itself, by being a `RecurrentNet` (a memory's `state_size`, or its layers without one)."""
    if name not in NETWORKS:
        return False
    spec = NETWORKS[name]
    if spec.name not in _RECURRENT:
        with torch.random.fork_rng(devices=[]):  # a throwaway build must not move the caller's seeded draws
            _RECURRENT[spec.name] = isinstance(build_network(spec.name), RecurrentNet)
    return _RECURRENT[spec.name]


_RECURRENT: dict[str, bool] = {}  # by name, as `recurrent` found it
CHANNELS = {"luminance": 1, "rgb": 3}  # each preprocessing's channels (`preprocess.py`)


def build_network(
    name: str, *, height: int = 90, width: int = 120, outputs: int = 3, **hyperparameters: Any
) -> nn.Module:
    """A fresh network by name; unknown names and hyperparameters are clear errors."""
    spec = NETWORKS.get(name)
    if spec is None:
        raise KeyError(f"unknown network {name!r}; networks are {sorted(NETWORKS)}")
    params = {**spec.defaults, **hyperparameters}
    unknown = set(params) - set(spec.defaults)
    if unknown:
        raise KeyError(f"network {name!r} has no hyperparameters {sorted(unknown)}; it has {sorted(spec.defaults)}")
    return spec.build(channels=spec.channels, height=height, width=width, outputs=outputs, **params)


RECURRENT_DEFAULTS = {"hidden": 500, "memory": 128}
HEAD_DEFAULTS = {"dropout": 0.0, "heads": 1}  # a frame network's head: one member, no dropout (`convnets`)
register_network("paper_cnn", PaperCNN, preprocessing="luminance", defaults={"hidden": 500, **HEAD_DEFAULTS})
register_network("rgb_cnn", PaperCNN, preprocessing="rgb", defaults={"hidden": 500, **HEAD_DEFAULTS})
register_network("small_cnn", SmallCNN, preprocessing="luminance", defaults={"hidden": 128, **HEAD_DEFAULTS})
register_network("paper_gru", compose(), preprocessing="luminance", defaults=RECURRENT_DEFAULTS)
register_network("rgb_gru", compose(), preprocessing="rgb", defaults=RECURRENT_DEFAULTS)
register_network("rgb_gru_track", compose(tracker="action_gru"), preprocessing="rgb", defaults=RECURRENT_DEFAULTS)
