"""The research wing's networks: ablations of the product's recurrent networks, each a part of its own or a
composition of parts (`prediction_server.recurrent`), registered when this module is imported:

    prediction-server train --import activenav_research.networks --network rgb_gru_act ...

| name | what it changes (the part) |
|---|---|
| `rgb_gru_act` | the memory's GRU also reads the previous action (`gru_action`) |
| `rgb_gru_track_known` | the tracker also says whether the teacher heads for a target (`action_gru_known`) |
| `rgb_gru_fc` | the encoder's fc layer learns with the memory, only the convolutions frozen (`conv`) |
| `rgb_gru_track_fc` | the same for `rgb_gru_track` |
| `rgb_gru_x3` | three memories on one encoder, each on its own loss, acting by their mean policy |
| `paper_gru_nomemory` | the GRU from zeros at every frame (`none`): the control for what the memory adds |
| `NAME_ensemble` | members of a composed recurrent network on its one encoder (`activenav-research ensemble`) |
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from prediction_server.networks import NETWORKS, RecurrentNet, compose, register_network
from prediction_server.recurrent import GOAL_OUTPUTS, Encoder, Layers, Memory, Tracker, register_part


class ConvEncoder(Encoder):
    """`conv`: a frame's code is its convolutions' output (70 × 8 × 11 on a 90×120 frame), and the encoder's fc
    layer + ReLU run before the memory, in fp32, learning with it: the fc layer the frame network trained for
    one frame's action may drop what a memory needs from frame to frame, such as how the view turned."""

    frozen = ("features.",)

    def code_size(self, net: RecurrentNet) -> int:
        return net.head[1].in_features

    def encode(self, net: RecurrentNet, x: torch.Tensor) -> torch.Tensor:
        return net.features(x).flatten(1)

    def codes(self, net: RecurrentNet, codes: torch.Tensor) -> torch.Tensor:
        return net.head[2](net.head[1](codes))

    def autocast(self, net: RecurrentNet) -> list[nn.Module]:
        return [net.features]


class ActionMemory(Memory):
    """`gru_action`: the memory's GRU also reads, beside each code, a one-hot of the action taken at the frame
    before (zeros at a round's start, or for an action without an output)."""

    reads_action = True

    def layers(self, code: int, units: int, outputs: int) -> dict[str, nn.Module]:
        return {"project": nn.Sequential(nn.Linear(code, units), nn.ReLU()),
                "gru": nn.GRU(units + outputs, units, batch_first=True)}  # fmt: skip

    def run(self, layers: Layers, z: torch.Tensor, states: Sequence[torch.Tensor | None],
            previous: torch.Tensor | None) -> tuple[list[torch.Tensor], torch.Tensor, list[torch.Tensor]]:  # fmt: skip
        memory, h = layers["gru"](torch.cat([z, previous], dim=-1), states[0])
        return [z, memory], memory, [h]


class NoMemory(Memory):
    """`none`: the same layers as `gru`, the GRU started from zeros at every frame (T sequences of one frame)."""

    remembers = False

    def state_sizes(self, units: int) -> tuple[int, ...]:
        return ()

    def run(self, layers: Layers, z: torch.Tensor, states: Sequence[torch.Tensor | None],
            previous: torch.Tensor | None) -> tuple[list[torch.Tensor], torch.Tensor, list[torch.Tensor]]:  # fmt: skip
        memory = layers["gru"](z.reshape(-1, 1, z.shape[-1]))[0].reshape(z.shape)
        return [z, memory], memory, []


class KnownTracker(Tracker):
    """`action_gru_known`: the tracker's fourth output, a logit, says whether the teacher heads for a target at
    all (fitted to `goal_targets`' fourth column): the policy can tell a target out of view from none known."""

    goal_outputs = GOAL_OUTPUTS + 1


class EnsembleNet(RecurrentNet):
    """`heads` members (memory, head, tracker each: `members.K.*`) on one encoder, each initialised and trained
    on its own loss; the output is their average policy, the state theirs side by side (then the action taken,
    the argmax of that average, where a part reads it)."""

    def __init__(self, *args: Any, heads: int = 2, **kwargs: Any) -> None:
        if heads < 2:
            raise ValueError(f"an ensemble has two or more members, got heads={heads}")
        self.count = heads  # read by `build_members`, which `RecurrentNet.__init__` calls
        super().__init__(*args, **kwargs)

    def build_members(self) -> None:
        self.members = nn.ModuleList(nn.ModuleDict(self.member_layers()) for _ in range(self.count))

    def member_sets(self) -> list[Layers]:
        return list(self.members)


def ensemble_of(base: str) -> str:
    """Register `BASE_ensemble`, members of the composed recurrent network `base` (default 2 members); its name."""
    spec = NETWORKS[base]
    parts = dict(spec.build.parts)  # type: ignore[attr-defined]

    def build(**hyperparameters: Any) -> EnsembleNet:
        return EnsembleNet(**hyperparameters, encoder=parts["encoder"], memory_part=parts["memory"],
                           tracker=parts["tracker"])  # fmt: skip

    build.parts = parts  # type: ignore[attr-defined]
    build.base = base  # type: ignore[attr-defined]
    name = f"{base}_ensemble"
    register_network(name, build, preprocessing=spec.preprocessing, defaults={**spec.defaults, "heads": 2},
                     replace=True)  # fmt: skip
    return name


register_part("encoder", "conv", ConvEncoder)
register_part("memory", "gru_action", ActionMemory)
register_part("memory", "none", NoMemory)
register_part("tracker", "action_gru_known", KnownTracker)

DEFAULTS = {"hidden": 500, "memory": 128}
for _name, _build, _preprocessing in (
    ("rgb_gru_act", compose(memory="gru_action"), "rgb"),
    ("rgb_gru_track_known", compose(tracker="action_gru_known"), "rgb"),
    ("rgb_gru_fc", compose(encoder="conv"), "rgb"),
    ("rgb_gru_track_fc", compose(encoder="conv", tracker="action_gru"), "rgb"),
    ("paper_gru_nomemory", compose(memory="none"), "luminance"),
):
    register_network(_name, _build, preprocessing=_preprocessing, defaults=DEFAULTS, replace=True)

ENSEMBLES = {base: ensemble_of(base)
             for base in ("paper_gru", "rgb_gru", "rgb_gru_act", "rgb_gru_track", "rgb_gru_track_known")}  # fmt: skip
# three memories on one encoder, each trained on its own loss: the first ensemble, trained together
register_network("rgb_gru_x3", NETWORKS["rgb_gru_ensemble"].build, preprocessing="rgb",
                 defaults={**DEFAULTS, "heads": 3}, replace=True)  # fmt: skip
