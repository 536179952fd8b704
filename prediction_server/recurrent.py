"""Networks with a memory, composed of parts: an encoder, a memory, an optional tracker, a policy head.

sample-factory composes its models as encoder → core → decoder, each part replaced by name; this module does
the same for the recurrent networks. A part is a small stateless object that makes its layers and runs them;
the network (`RecurrentNet`) holds the layers under the part's names, so the parameters keep the flat names
the model files have always used (`features.*`, `head.1.*`, `project.*`, `gru.*`, `out.*`, `track.*`,
`track_out.*`). Parts are registered by kind and name (`register_part`); `compose` puts a network together
from names, and `prediction_server.networks` registers the product's compositions:

| part | name | what |
|---|---|---|
| encoder | `frozen` | a frame network's convolutions and fc + ReLU (`features`, `head`), frozen: codes |
| memory | `gru` | fc `memory` + ReLU on the code (`project`), a GRU of `memory` units over the round (`gru`) |
| tracker | `action_gru` | a GRU (`track`) on the projected code and the previous action, and a linear layer |
| | | (`track_out`): where the teacher's target is (sin, cos of its bearing, its distance / 4 m), fitted |
| | | by the recipe's `aux_goal` alone; the head reads that estimate, detached |
| head | (always) | a linear layer (`out`) from the memory's outputs (and the tracker's estimate) to the logits |

The state a network carries is each part's GRU state in turn (memory, then tracker), then, where a part
reads the previous action, that action's one-hot: playing, the network feeds back its own argmax (right
where the agent acts by argmax, as `evaluate` does); training, the actions recorded.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from prediction_server.convnets import PaperCNN, mean_policy

GOAL_OUTPUTS = 3  # where the teacher's target is, as a tracker says it (`train_recurrent.goal_targets`)
Layers = Mapping[str, nn.Module]


class Encoder:
    """The `frozen` encoder: `PaperCNN`'s convolutions and fc + ReLU, as a trained frame network leaves them."""

    frozen: tuple[str, ...] = ("features.", "head.1.")  # the parameters training leaves as `--init` gave them

    def code_size(self, net: RecurrentNet) -> int:
        """Numbers of a frame's code (`encode`'s output)."""
        return net.head[1].out_features

    def encode(self, net: RecurrentNet, x: torch.Tensor) -> torch.Tensor:
        """Frames (N, C, H, W) → codes (N, `code_size`)."""
        return net.head(net.features(x))

    def codes(self, net: RecurrentNet, codes: torch.Tensor) -> torch.Tensor:
        """What the memory reads of codes (B, T, code): here the codes themselves."""
        return codes

    def autocast(self, net: RecurrentNet) -> list[nn.Module]:
        """The layers inference runs under autocast (the rest runs in fp32)."""
        return [net.features, net.head]


class Memory:
    """The `gru` memory: fc `units` + ReLU on each code (`project`), a GRU of `units` over the frames (`gru`)."""

    reads_action = False  # whether its GRU reads the previous action
    remembers = True  # whether its state goes from frame to frame (a part that does not is a control)

    def layers(self, code: int, units: int, outputs: int) -> dict[str, nn.Module]:
        """Its layers, by name."""
        return {
            "project": nn.Sequential(nn.Linear(code, units), nn.ReLU()),
            "gru": nn.GRU(units, units, batch_first=True),
        }

    def state_sizes(self, units: int) -> tuple[int, ...]:
        """The numbers of state of each of its GRUs."""
        return (units,)

    def head_inputs(self, units: int) -> int:
        """How many numbers it gives the head."""
        return 2 * units

    def run(self, layers: Layers, z: torch.Tensor, states: Sequence[torch.Tensor | None],
            previous: torch.Tensor | None) -> tuple[list[torch.Tensor], torch.Tensor, list[torch.Tensor]]:  # fmt: skip
        """Projected codes `z` (B, T, units) from the GRU states `states` (each (1, B, units) or None: zeros) →
        what the head reads, what an auxiliary target reads (the GRU's outputs), and the states after."""
        memory, h = layers["gru"](z, states[0])
        return [z, memory], memory, [h]


class Tracker:
    """The `action_gru` tracker: a GRU (`track`) on the projected code and the previous action, and `track_out`
    (`goal_outputs` numbers: where the teacher's target is). The policy's loss never reaches it (detached), so
    the actions reach the policy only as where the target is, not as a habit to copy."""

    reads_action = True
    goal_outputs = GOAL_OUTPUTS

    def layers(self, units: int, outputs: int) -> dict[str, nn.Module]:
        """Its layers, by name."""
        return {"track": nn.GRU(units + outputs, units, batch_first=True),
                "track_out": nn.Linear(units, self.goal_outputs)}  # fmt: skip

    def state_sizes(self, units: int) -> tuple[int, ...]:
        """The numbers of state of its GRU."""
        return (units,)

    def run(self, layers: Layers, z: torch.Tensor, states: Sequence[torch.Tensor | None],
            previous: torch.Tensor | None) -> tuple[list[torch.Tensor], torch.Tensor, list[torch.Tensor]]:  # fmt: skip
        """As `Memory.run`: the head reads its estimate (detached); an auxiliary target reads its GRU."""
        tracked, k = layers["track"](torch.cat([z, previous], dim=-1), states[0])
        return [layers["track_out"](tracked).detach()], tracked, [k]


PARTS: dict[str, dict[str, Any]] = {"encoder": {"frozen": Encoder}, "memory": {"gru": Memory},
                                    "tracker": {"action_gru": Tracker}}  # fmt: skip


def register_part(kind: str, name: str, part: type) -> None:
    """Register a part class (an encoder, memory or tracker of the interface above) for `compose` by name; a
    name taken by another class is a `ValueError`."""
    if kind not in PARTS:
        raise ValueError(f"no kind of part {kind!r}; the kinds are {', '.join(PARTS)}")
    known = PARTS[kind].get(name)
    if known is not None and known is not part:
        raise ValueError(f"{kind} {name!r} is registered already, as {known.__qualname__}")
    PARTS[kind][name] = part


def part(kind: str, name: str) -> Any:
    """A fresh part of `kind` by name; an unknown name is a `KeyError` naming the known ones."""
    if name not in PARTS[kind]:
        raise KeyError(f"no {kind} part {name!r}; the {kind} parts are {sorted(PARTS[kind])}")
    return PARTS[kind][name]()


def compose(encoder: str = "frozen", memory: str = "gru", tracker: str | None = None) -> Callable[..., RecurrentNet]:
    """A network builder (`register_network`'s `build`) of the parts named; `parts` on it names them."""

    def build(**hyperparameters: Any) -> RecurrentNet:
        return RecurrentNet(**hyperparameters, encoder=encoder, memory_part=memory, tracker=tracker)

    build.parts = {"encoder": encoder, "memory": memory, "tracker": tracker}  # type: ignore[attr-defined]
    return build


class RecurrentNet(nn.Module):
    """A frame network's encoder, a memory, an optional tracker and a linear head, composed of parts (the module
    docstring). `forward(x, state)` → (logits, next state), state (N, `state_size`) float32, zeros at a round's
    first frame; training runs whole rounds on the encoder's codes (`encode`, then `member_outputs`)."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 500,
                 memory: int = 128, *, encoder: str = "frozen", memory_part: str = "gru",
                 tracker: str | None = None) -> None:  # fmt: skip
        super().__init__()
        cnn = PaperCNN(channels, height, width, outputs, hidden)
        self.features = cnn.features
        self.head = cnn.head[:3]  # Flatten, Linear, ReLU: `paper_cnn`'s parameter names
        self.encoder_part = part("encoder", encoder)
        self.memory_part = part("memory", memory_part)
        self.tracker_part = part("tracker", tracker) if tracker else None
        self.memory = memory
        self.outputs = outputs
        self.hidden = hidden
        self.code_size = self.encoder_part.code_size(self)
        self.build_members()

    def build_members(self) -> None:
        """Make the layers of the memory, head and tracker (in that order: the order of the seeded draws) under
        their names."""
        layers = self.member_layers()
        for name, layer in layers.items():
            self.add_module(name, layer)
        self.layer_names = tuple(layers)

    def member_layers(self) -> dict[str, nn.Module]:
        """One member's fresh layers: the memory's, the head (`out`), the tracker's."""
        units, outputs = self.memory, self.outputs
        layers = self.memory_part.layers(self.hidden, units, outputs)
        extra = self.tracker_part.goal_outputs if self.tracker_part else 0
        layers["out"] = nn.Linear(self.memory_part.head_inputs(units) + extra, outputs)
        if self.tracker_part:
            layers.update(self.tracker_part.layers(units, outputs))
        return layers

    def member_sets(self) -> list[Layers]:
        """Each member's layers by name (one here; an ensemble has several)."""
        return [{name: getattr(self, name) for name in self.layer_names}]

    @property
    def heads(self) -> int:
        """How many members act together (their average policy)."""
        return len(self.member_sets())

    @property
    def frozen(self) -> tuple[str, ...]:
        """The parameter names (prefixes) training leaves as `--init` gave them."""
        return self.encoder_part.frozen

    @property
    def reads_action(self) -> bool:
        """Whether a part reads the previous action (its state then ends with it)."""
        return self.memory_part.reads_action or bool(self.tracker_part and self.tracker_part.reads_action)

    @property
    def remember(self) -> bool:
        """Whether the memory carries anything from frame to frame."""
        return self.memory_part.remembers

    @property
    def state_size(self) -> int:
        """Numbers of state from frame to frame (0: none)."""
        if not self.remember:
            return 0
        own = sum(self.memory_part.state_sizes(self.memory)) + sum(
            self.tracker_part.state_sizes(self.memory) if self.tracker_part else ()
        )
        return own * self.heads + (self.outputs if self.reads_action else 0)

    def track_outs(self) -> list[nn.Module]:
        """Each member's `track_out` (a network with a tracker), in member order."""
        return [m["track_out"] for m in self.member_sets()] if self.tracker_part else []

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Frames (N, C, H, W) → their codes (N, `code_size`): what the rest of the network sees of a frame."""
        return self.encoder_part.encode(self, x)

    def member_outputs(
        self, codes: torch.Tensor, state: torch.Tensor | None = None, actions: torch.Tensor | None = None
    ) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
        """Codes (B, T, code) → each member's logits (B, T, outputs), what an auxiliary target reads of it (the
        tracker's GRU outputs where there is one, else the memory's), and the state after them (B, state_size);
        `state` None is a round's start. Where a part reads the previous action, `actions` (B, T) int64 are the
        actions taken at those frames (an index without an output, such as -100, feeds zeros); None feeds the
        network's own argmax back, a frame at a time. Otherwise `actions` is ignored."""
        codes = self.encoder_part.codes(self, codes)
        return run_members(self, self.member_sets(), codes, state, actions)

    def member_logits(self, codes: torch.Tensor,
                      state: torch.Tensor | None = None) -> tuple[list[torch.Tensor], torch.Tensor]:  # fmt: skip
        """Each member's logits and the state after them: what training fits, one loss per member."""
        logits, _, state = self.member_outputs(codes, state)
        return logits, state

    def sequence(self, codes: torch.Tensor, state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Codes (B, T, code) of T consecutive frames → logits (B, T, outputs) and the state after them; several
        members: the log of their mean softmax."""
        logits, state = self.member_logits(codes, state)
        return mean_policy(logits), state

    def forward(self, x: torch.Tensor,
                state: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor] | torch.Tensor:  # fmt: skip
        """One frame per row: logits (N, outputs) and the next state (N, state_size); the logits alone where
        nothing is remembered. The encoder runs in the caller's precision, the rest in fp32 (as training)."""
        code = self.encode(x)
        with torch.autocast(x.device.type, enabled=False):
            logits, state = self.sequence(code.float()[:, None], None if state is None else state.float())
        return logits[:, 0] if not self.remember else (logits[:, 0], state)


def run_members(
    net: RecurrentNet,
    members: list[Layers],
    codes: torch.Tensor,
    state: torch.Tensor | None,
    actions: torch.Tensor | None,
) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    """`RecurrentNet.member_outputs` for the members' layers `members` (an ensemble's several share it)."""
    core, tracker, units, outputs = net.memory_part, net.tracker_part, net.memory, net.outputs
    sizes = [*core.state_sizes(units), *(tracker.state_sizes(units) if tracker else ())] if core.remembers else []
    per = sum(sizes)
    if state is None:
        hs: list[list[torch.Tensor | None]] = [[None] * len(sizes) for _ in members]
        before = codes.new_zeros(codes.shape[0], outputs)
    else:
        bounds = [sum(sizes[:j]) for j in range(len(sizes) + 1)]
        hs = [[state[:, i * per + a : i * per + b][None].contiguous() for a, b in itertools.pairwise(bounds)]
              for i in range(len(members))]  # fmt: skip
        before = state[:, -outputs:] if net.reads_action else codes.new_zeros(codes.shape[0], outputs)
    zs = [m["project"](codes) for m in members]
    split = len(core.state_sizes(units)) if core.remembers else 0

    def run(i: int, z: torch.Tensor, previous: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Member i on frames (B, t, ·) → its logits and what an auxiliary target reads (states kept in `hs`)."""
        m = members[i]
        inputs, reads, mine = core.run(m, z, hs[i][:split], previous)
        if tracker is not None:
            more, reads, theirs = tracker.run(m, z, hs[i][split:], previous)
            inputs, mine = inputs + more, mine + theirs
        hs[i] = list(mine)
        return m["out"](torch.cat(inputs, dim=-1)), reads

    if not net.reads_action:
        logits, reads = map(list, zip(*(run(i, zs[i], None) for i in range(len(members))), strict=True))
        last = None
    elif actions is not None:
        taken = nn.functional.one_hot(actions.clamp(0, outputs), outputs + 1)[..., :outputs]
        taken = taken.to(zs[0].dtype) * (actions >= 0)[..., None]
        previous = torch.cat([before[:, None], taken[:, :-1]], dim=1)
        logits, reads = map(list, zip(*(run(i, zs[i], previous) for i in range(len(members))), strict=True))
        last = taken[:, -1]
    else:  # playing: each frame's argmax (of the members' mean policy) is the next frame's previous action
        rows: list[list[torch.Tensor]] = [[] for _ in members]
        pieces: list[list[torch.Tensor]] = [[] for _ in members]
        last = before
        for t in range(codes.shape[1]):
            frame = [run(i, zs[i][:, t : t + 1], last[:, None]) for i in range(len(members))]
            for i, (row, piece) in enumerate(frame):
                rows[i].append(row)
                pieces[i].append(piece)
            mean = mean_policy([row for row, _ in frame])
            last = nn.functional.one_hot(mean[:, 0].argmax(-1), outputs).to(zs[0].dtype)
        logits = [torch.cat(r, dim=1) for r in rows]
        reads = [torch.cat(p, dim=1) for p in pieces]
    kept = [h[0] for states in hs for h in states if h is not None]
    kept += [last] if last is not None else []
    return logits, reads, torch.cat(kept, dim=-1) if kept else codes.new_zeros(codes.shape[0], 0)
