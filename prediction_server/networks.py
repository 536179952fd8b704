"""The networks, by name. Each declares its preprocessing and its outputs; a model file names one of them.

| name | input | layers |
|---|---|---|
| `paper_cnn` | 1×90×120 luminance | Table 1 of the paper: conv 20@7×9, pool 2, conv 50@5×5, pool 2, conv 70@4×5, |
| | | pool 2 (tanh after each pooling, as the original code), fc 500 + ReLU, 3 outputs |
| `rgb_cnn` | 3×90×120 RGB | the same layers on colour |
| `small_cnn` | 1×90×120 luminance | conv 16@5×5 stride 2, conv 32@3×3/2, conv 32@3×3/2 (ReLU), fc 128, 3 outputs |
| `paper_gru` | 1×90×120 luminance + state | `paper_cnn`'s layers to fc 500 + ReLU (the encoder), fc 128 + ReLU, |
| | | a GRU of 128 (the memory, carried from frame to frame), 3 outputs from [fc 128, GRU 128] |
| `rgb_gru` | 3×90×120 RGB + state | the same on colour |
| `rgb_gru_fc` | 3×90×120 RGB + state | `rgb_gru` with its fc 500 learning with the memory (only the |
| | | convolutions frozen) |
| `rgb_gru_x3` | 3×90×120 RGB + state | `rgb_gru`'s encoder and three memories (fc, GRU, outputs each), trained |
| | | each on its own loss; the output is their mean policy, the state theirs side by side |

A recurrent network (`state_size` > 0) maps a frame and the state its last frame left to logits and the
next state: `forward(x, state)` → `(logits, state)`, state (N, state_size) float32, zeros at a round's first
frame. Its encoder's parameters are named as `paper_cnn`'s (`features.*`, `head.1.*`), so a trained
`paper_cnn` (or `rgb_cnn`) gives it its encoder (`prediction-server train --init`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

# The teacher never goes backward, so the networks choose among three actions (the paper's order).
DEFAULT_ACTIONS = ("turn_left", "turn_right", "forward")


class ConvNet(nn.Module):
    """Convolutional `features`, then fully connected `hidden` + ReLU, then `outputs` logits."""

    def __init__(self, features: nn.Sequential, channels: int, height: int, width: int, outputs: int, hidden: int):
        super().__init__()
        self.features = features
        with torch.no_grad():
            flat = self.features(torch.zeros(1, channels, height, width)).numel()
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(flat, hidden), nn.ReLU(), nn.Linear(hidden, outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (N, outputs)."""
        return self.head(self.features(x))


class PaperCNN(ConvNet):
    """Table 1 of the paper; `channels` 1 (luminance) or 3 (RGB)."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 500):
        features = nn.Sequential(
            nn.Conv2d(channels, 20, kernel_size=(7, 9)),
            nn.MaxPool2d(2),
            nn.Tanh(),
            nn.Conv2d(20, 50, kernel_size=5),
            nn.MaxPool2d(2),
            nn.Tanh(),
            nn.Conv2d(50, 70, kernel_size=(4, 5)),
            nn.MaxPool2d(2),
            nn.Tanh(),
        )
        super().__init__(features, channels, height, width, outputs, hidden)


class SmallCNN(ConvNet):
    """A smaller, faster network with strided convolutions."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 128):
        features = nn.Sequential(
            nn.Conv2d(channels, 16, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2),
            nn.ReLU(),
        )
        super().__init__(features, channels, height, width, outputs, hidden)


GOAL_OUTPUTS = 3  # where the teacher's target is, as a tracker says it (`train_recurrent.goal_targets`)


class RecurrentNet(nn.Module):
    """`PaperCNN`'s encoder (convolutions, fc `hidden` + ReLU), fc `memory` + ReLU, a one-layer GRU of `memory`
    over the frames of a round, and `outputs` logits from the frame's code and the GRU's state together.

    With `remember=False` the GRU starts from zeros at every frame: the same layers and training, each frame
    on its own (a feed-forward network, `state_size` 0; `forward` returns the logits alone). It is the control
    that separates what the memory adds from what the frozen codes and the data give.

    With `heads` > 1 the encoder feeds that many memories (fc, GRU, outputs each, `members.K.*`), each
    initialised on its own and trained on its own loss (`member_logits`); the network's output is their
    average policy, log(mean of their softmaxes), and its state theirs side by side (`heads` × `memory`).
    One member is the plain network, its parameters named `project.*`, `gru.*`, `out.*`.

    With `last_action` (one member, remembering) the GRU also reads, beside each frame's code, a one-hot of the
    action taken at the frame before (zeros at a round's start, or for an action without an output): the
    agent's own motion, which a memory of a target out of view must otherwise infer from the frames. Training
    feeds the recorded actions (`member_outputs(..., actions=)`: a teacher's data set, where the label is the
    action taken); playing, the network feeds back its own argmax, carried at the end of the state
    (`state_size` = `memory` + `outputs`): right where the agent acts by argmax, as `evaluate` does.

    With `tracker` (remembering) the previous action goes to a second GRU of `memory` instead, the
    tracker, whose linear layer `track_out` says where the teacher's target is (sin, cos of its bearing, its
    distance / 4 m: `train_recurrent.goal_targets`, fitted by `--aux-goal` alone); the policy reads the frame's
    code, its own GRU's output and that estimate, detached: the policy's loss never reaches the tracker, so
    the actions reach the policy only as where the target is, not as a habit to copy. State: the policy GRU's,
    the tracker's, then the last action's one-hot (2 × `memory` + `outputs`). With `track_known` the tracker
    also says whether the teacher heads for a target at all (a fourth output, a logit, fitted to `goal_targets`'
    fourth column): the policy can then tell a target out of view from none known, where the other three
    outputs are not fitted.

    `last_action` and `tracker` take `heads` too: each member has its own memory (and tracker), and every
    member reads the one action the network took, the argmax of their average policy (playing) or the
    recorded action (training). State: each member's memories in turn, then the last action's one-hot.
    `ensemble_models` makes such a network of separately trained ones that share their frozen encoder.

    With `tune_fc` the encoder's fc layer belongs to the part that learns: a frame's code is its convolutions'
    output (flattened, `code_size` 70 × 8 × 11 on a 90×120 frame), and fc + ReLU run in `sequence`, in fp32,
    before the memory. Only the convolutions are then frozen (`frozen`): the fc layer the frame network
    trained for one frame's action may drop what a memory needs from frame to frame, such as how the view
    turned."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 500,
                 memory: int = 128, remember: bool = True, heads: int = 1, last_action: bool = False,
                 tracker: bool = False, tune_fc: bool = False, track_known: bool = False):  # fmt: skip
        super().__init__()
        if heads < 1 or (heads > 1 and not remember):
            raise ValueError(f"a recurrent network has one or more remembering heads, got {heads}, {remember=}")
        if (last_action or tracker) and (not remember or (last_action and tracker)):
            raise ValueError(f"last_action or tracker needs remembering members, got {heads=}, {remember=}, "
                             f"{last_action=}, {tracker=}")  # fmt: skip
        if track_known and not tracker:
            raise ValueError("track_known is an output of a tracker: it needs tracker=True")
        goal_outputs = GOAL_OUTPUTS + track_known
        encoder = PaperCNN(channels, height, width, outputs, hidden)
        self.features = encoder.features
        self.head = encoder.head[:3]  # Flatten, Linear, ReLU: `paper_cnn`'s parameter names

        def member() -> dict[str, nn.Module]:
            layers = {"project": nn.Sequential(nn.Linear(hidden, memory), nn.ReLU()),
                      "gru": nn.GRU(memory + (outputs if last_action else 0), memory, batch_first=True),
                      "out": nn.Linear(2 * memory + (goal_outputs if tracker else 0), outputs)}  # fmt: skip
            if tracker:
                layers["track"] = nn.GRU(memory + outputs, memory, batch_first=True)
                layers["track_out"] = nn.Linear(memory, goal_outputs)
            return layers

        if heads == 1:
            for name, layer in member().items():
                self.add_module(name, layer)
        else:
            self.members = nn.ModuleList(nn.ModuleDict(member()) for _ in range(heads))
        self.remember = remember
        self.heads = heads
        self.memory = memory
        self.outputs = outputs
        self.last_action = last_action
        self.tracker = tracker
        self.track_known = track_known
        self.state_size = 0
        if remember:
            self.state_size = memory * heads * (1 + tracker) + (outputs if last_action or tracker else 0)
        self.tune_fc = tune_fc
        self.code_size = self.head[1].in_features if tune_fc else hidden
        # the parameters that stay as --init gave them, by name (`train_recurrent` freezes them)
        self.frozen = ("features.",) if tune_fc else ("features.", "head.1.")

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Frames (N, C, H, W) → their codes (N, `code_size`): what the recurrent part sees of a frame (the
        frozen part's output: fc + ReLU included, unless `tune_fc`)."""
        return self.features(x).flatten(1) if self.tune_fc else self.head(self.features(x))

    def _member_layers(self) -> list[Mapping[str, nn.Module]]:
        """Each member's layers by name (`project`, `gru`, `out`; with `tracker` also `track`, `track_out`)."""
        if self.heads > 1:
            return list(self.members)
        names = ("project", "gru", "out") + (("track", "track_out") if self.tracker else ())
        return [{name: getattr(self, name) for name in names}]

    def _members(self) -> list[tuple[nn.Module, nn.Module, nn.Module]]:
        return [(m["project"], m["gru"], m["out"]) for m in self._member_layers()]

    def track_outs(self) -> list[nn.Module]:
        """Each member's `track_out` (a `tracker` network), in member order."""
        return [m["track_out"] for m in self._member_layers()] if self.tracker else []

    def member_outputs(
        self, codes: torch.Tensor, state: torch.Tensor | None = None, actions: torch.Tensor | None = None
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
        """Codes (B, T, code) → each member's logits (B, T, outputs), its GRU's outputs (B, T, memory: what
        an auxiliary target reads the memory from), and the state after them (B, state_size); `state` None is a
        round's start. With `last_action` or `tracker`, `actions` (B, T) int64 are the actions taken at those
        frames (an index without an output, such as -100, feeds zeros); None feeds the network's own argmax
        back, a frame at a time; a `tracker` network's outputs are then its tracker's. Otherwise `actions` is
        ignored. Codes are `encode`'s (B, T, `code_size`)."""
        if self.tune_fc:
            codes = self.head[2](self.head[1](codes))
        if self.last_action or self.tracker:
            return self._action_outputs(codes, state, actions)
        logits, memories, states = [], [], []
        chunks = [None] * self.heads if state is None else state.split(self.memory, dim=-1)
        for (project, gru, out), h in zip(self._members(), chunks, strict=True):
            z = project(codes)
            if not self.remember:  # every frame from zeros: T sequences of one frame
                memory = gru(z.reshape(-1, 1, z.shape[-1]))[0].reshape(z.shape)
                last = torch.zeros_like(memory[:, -1])[None]
            else:
                memory, last = gru(z, None if h is None else h[None].contiguous())
            logits.append(out(torch.cat([z, memory], dim=-1)))
            memories.append(memory)
            states.append(last[0])
        return logits, memories, states[0] if self.heads == 1 else torch.cat(states, dim=-1)

    def _action_outputs(
        self, codes: torch.Tensor, state: torch.Tensor | None, actions: torch.Tensor | None
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
        """`member_outputs` of a `last_action` or `tracker` network (the class docstring)."""
        size, outputs = self.memory, self.outputs
        per = size * (2 if self.tracker else 1)  # state numbers of one member
        layers = self._member_layers()
        if state is None:
            hs: list[Any] = [None] * self.heads
            ks: list[Any] = [None] * self.heads
            before = codes.new_zeros(codes.shape[0], outputs)
        else:
            before = state[:, -outputs:]
            hs = [state[:, i * per : i * per + size][None].contiguous() for i in range(self.heads)]
            ks = [state[:, i * per + size : (i + 1) * per][None].contiguous() if self.tracker else None
                  for i in range(self.heads)]  # fmt: skip
        zs = [m["project"](codes) for m in layers]

        def run(i: int, z: torch.Tensor, previous: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """Member i on frames (B, t, ·) with the previous actions → logits, what the auxiliary target reads
            (its states kept in `hs`, `ks`)."""
            m = layers[i]
            if not self.tracker:
                memory, hs[i] = m["gru"](torch.cat([z, previous], dim=-1), hs[i])
                return m["out"](torch.cat([z, memory], dim=-1)), memory
            memory, hs[i] = m["gru"](z, hs[i])
            tracked, ks[i] = m["track"](torch.cat([z, previous], dim=-1), ks[i])
            return m["out"](torch.cat([z, memory, m["track_out"](tracked).detach()], dim=-1)), tracked

        if actions is not None:
            taken = nn.functional.one_hot(actions.clamp(0, outputs), outputs + 1)[..., :outputs]
            taken = taken.to(zs[0].dtype) * (actions >= 0)[..., None]
            previous = torch.cat([before[:, None], taken[:, :-1]], dim=1)
            logits, reads = map(list, zip(*(run(i, zs[i], previous) for i in range(self.heads)), strict=True))
            last = taken[:, -1]
        else:  # playing: each frame's argmax (of the members' mean policy) is the next frame's previous action
            rows: list[list[torch.Tensor]] = [[] for _ in layers]
            pieces: list[list[torch.Tensor]] = [[] for _ in layers]
            last = before
            for t in range(codes.shape[1]):
                frame = [run(i, zs[i][:, t : t + 1], last[:, None]) for i in range(self.heads)]
                for i, (row, piece) in enumerate(frame):
                    rows[i].append(row)
                    pieces[i].append(piece)
                mean = mean_policy([row for row, _ in frame])
                last = nn.functional.one_hot(mean[:, 0].argmax(-1), outputs).to(zs[0].dtype)
            logits = [torch.cat(r, dim=1) for r in rows]
            reads = [torch.cat(p, dim=1) for p in pieces]
        kept = [x[0] for i in range(self.heads) for x in ([hs[i], ks[i]] if self.tracker else [hs[i]])]
        return logits, reads, torch.cat([*kept, last], dim=-1)

    def member_logits(
        self, codes: torch.Tensor, state: torch.Tensor | None = None
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Codes (B, T, hidden) → each member's logits (B, T, outputs) and the state after them (B,
        state_size); `state` None is a round's start. What training fits, one loss per member."""
        logits, _, state = self.member_outputs(codes, state)
        return logits, state

    def sequence(self, codes: torch.Tensor, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Codes (B, T, hidden) of T consecutive frames → logits (B, T, outputs) and the state after them
        (B, state_size); `state` None is a round's start. Several heads: the log of their mean softmax."""
        logits, state = self.member_logits(codes, state)
        return mean_policy(logits), state

    def forward(
        self, x: torch.Tensor, state: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor] | torch.Tensor:
        """One frame per row: logits (N, outputs) and the next state (N, state_size); the logits alone without
        a memory. The encoder runs in the caller's precision, the rest in fp32 (as `train_recurrent` trains
        it)."""
        code = self.encode(x)
        with torch.autocast(x.device.type, enabled=False):
            logits, state = self.sequence(code.float()[:, None], None if state is None else state.float())
        return logits[:, 0] if not self.remember else (logits[:, 0], state)


def mean_policy(logits: list[torch.Tensor]) -> torch.Tensor:
    """The members' average policy: the log of the mean of their softmaxes (…, outputs); a lone member's
    logits as they are."""
    if len(logits) == 1:
        return logits[0]
    return torch.stack([x.log_softmax(-1) for x in logits]).logsumexp(0) - math.log(len(logits))


def autocast_parts(module: nn.Module) -> list[nn.Module]:
    """The parts of `module` that inference runs under autocast: a recurrent network's frozen encoder (its
    memory and outputs, and with `tune_fc` its fc layer, run in fp32), all of any other network."""
    if not isinstance(module, RecurrentNet):
        return [module]
    return [module.features] if module.tune_fc else [module.features, module.head]


def feeds_argmax(module: nn.Module) -> bool:
    """Whether a network's state ends with its own last argmax, which its memory reads as the action taken
    (`last_action` and `tracker` networks): right only where the agent acts by argmax."""
    return bool(getattr(module, "last_action", False) or getattr(module, "tracker", False))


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


NETWORKS: dict[str, NetworkSpec] = {
    "paper_cnn": NetworkSpec("paper_cnn", PaperCNN, "luminance", 1, {"hidden": 500}),
    "rgb_cnn": NetworkSpec("rgb_cnn", PaperCNN, "rgb", 3, {"hidden": 500}),
    "small_cnn": NetworkSpec("small_cnn", SmallCNN, "luminance", 1, {"hidden": 128}),
    "paper_gru": NetworkSpec("paper_gru", RecurrentNet, "luminance", 1, {"hidden": 500, "memory": 128, "heads": 1}),
    "rgb_gru": NetworkSpec("rgb_gru", RecurrentNet, "rgb", 3, {"hidden": 500, "memory": 128, "heads": 1}),
    # rgb_gru whose memory also reads the action taken at the frame before (its own argmax, playing)
    "rgb_gru_act": NetworkSpec(
        "rgb_gru_act", RecurrentNet, "rgb", 3, {"hidden": 500, "memory": 128, "last_action": True, "heads": 1}
    ),
    # rgb_gru beside a tracker of the teacher's target that reads the previous action (trained by --aux-goal)
    "rgb_gru_track": NetworkSpec(
        "rgb_gru_track", RecurrentNet, "rgb", 3, {"hidden": 500, "memory": 128, "tracker": True, "heads": 1}
    ),
    # rgb_gru_track whose tracker also says whether the teacher heads for a target (searching: none)
    "rgb_gru_track_known": NetworkSpec(
        "rgb_gru_track_known",
        RecurrentNet,
        "rgb",
        3,
        {"hidden": 500, "memory": 128, "tracker": True, "track_known": True, "heads": 1},
    ),
    # rgb_gru whose encoder's fc layer learns with the memory (only the convolutions frozen)
    "rgb_gru_fc": NetworkSpec("rgb_gru_fc", RecurrentNet, "rgb", 3, {"hidden": 500, "memory": 128, "tune_fc": True}),
    # rgb_gru_track whose encoder's fc layer learns with the memory and the tracker (only the convolutions frozen;
    # no `heads`, as rgb_gru_fc: members share one encoder, and this one's fc layer is its own)
    "rgb_gru_track_fc": NetworkSpec(
        "rgb_gru_track_fc",
        RecurrentNet,
        "rgb",
        3,
        {"hidden": 500, "memory": 128, "tracker": True, "tune_fc": True},
    ),
    # three memories on one encoder, each trained on its own, acting by their average policy
    "rgb_gru_x3": NetworkSpec("rgb_gru_x3", RecurrentNet, "rgb", 3, {"hidden": 500, "memory": 128, "heads": 3}),
    # paper_gru without its memory (the GRU from zeros at every frame): the control for what the memory adds
    "paper_gru_nomemory": NetworkSpec(
        "paper_gru_nomemory", RecurrentNet, "luminance", 1, {"hidden": 500, "memory": 128, "remember": False}
    ),
}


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

    A name taken is a `ValueError` unless `replace`. Returns the spec."""
    if preprocessing not in CHANNELS:
        raise ValueError(f"preprocessing {preprocessing!r} is none of {sorted(CHANNELS)}")
    if name in NETWORKS and not replace:
        raise ValueError(f"network {name!r} is registered already; pass replace=True to replace it")
    spec = NetworkSpec(name, build, preprocessing, CHANNELS[preprocessing], dict(defaults or {}))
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
