"""A loaded model ready to answer: preprocessing, precision, the forward pass, probabilities, entropy."""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from prediction_server.modelfile import ModelSpec, load_model
from prediction_server.networks import autocast_parts, feeds_argmax, state_size
from prediction_server.preprocess import PREPROCESSING, precision_context, resolve_precision


@dataclass
class Prediction:
    """Probabilities (N, A) over `action_names`, their natural-log entropy (N,), and the argmax actions; for a
    recurrent model, the state (N, state_size) each frame leaves (None for a feed-forward one)."""

    probs: np.ndarray
    entropy: np.ndarray
    actions: list[str]
    state: np.ndarray | None = None
    hidden: torch.Tensor | None = None  # a frame network's hidden layer, kept where scores were asked for

    def rows(self, start: int, stop: int) -> Prediction:
        """Rows `start` .. `stop - 1`."""
        state = None if self.state is None else self.state[start:stop]
        hidden = None if self.hidden is None else self.hidden[start:stop]
        return Prediction(self.probs[start:stop], self.entropy[start:stop], self.actions[start:stop], state, hidden)


SCORES = ("bald", "disagreement")
"""The uncertainty scores a request may ask for (`Model.scores`), each a mutual information in nats:

- `disagreement`: among a network's heads (K ≥ 2), H(mean_k p_k) − mean_k H(p_k), query by committee's KL of the
  members to their consensus (McCallum and Nigam 1998);
- `bald`: among T dropout masks (dropout > 0), the same over the network's answers p_t under each mask (Houlsby
  et al. 2011, with MC dropout as Gal, Islam and Ghahramani 2017). A frame's masks are drawn from a generator
  seeded by the frame's bytes: its score does not depend on what else its batch held."""
PASSES = (2, 256)  # the fewest and most dropout masks a request may ask for
DEFAULT_PASSES = 16


def mutual_information(probs: np.ndarray) -> np.ndarray:
    """H(mean_s p_s) − mean_s H(p_s) for samples (N, S, A) of each row's distribution; ≥ 0, 0 where they agree."""
    return np.maximum(entropy(probs.mean(axis=1)) - entropy(probs).mean(axis=1), 0.0)


def entropy(probs: np.ndarray) -> np.ndarray:
    """H = −Σ p ln p per row (natural log, as the original code; at most ln A)."""
    p = np.clip(probs.astype(np.float64), 1e-12, 1.0)
    return -(p * np.log(p)).sum(axis=-1)


def resolve_device(device: str | torch.device) -> torch.device:
    """`auto` (CUDA where present, else the CPU), `cpu`, `cuda` or `cuda:N`; a `ValueError` for a CUDA device
    torch cannot see."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r}, but torch sees no CUDA device")
    try:
        return torch.device(device)
    except RuntimeError:
        raise ValueError(f"device {device!r} is not auto, cpu, cuda or cuda:N") from None


def _store_bf16(module: torch.nn.Module) -> None:
    """Keep the convolutions' and linear layers' weights of the autocast parts in bfloat16, so that a forward
    pass does not cast every weight again (autocast casts them to bfloat16 anyway: the outputs are the same,
    bit for bit; a test checks every registered network). Normalisations and a recurrent model's memory stay
    in fp32."""
    for part in autocast_parts(module):
        for layer in part.modules():
            if isinstance(layer, torch.nn.Conv2d | torch.nn.Linear):
                layer.to(torch.bfloat16)


def set_taken(state: np.ndarray, taken: list[str | None], action_names: tuple[str, ...], feeds: bool,
              name: str) -> np.ndarray:  # fmt: skip
    """`Model.with_taken` for a model of `action_names` whose state does (`feeds`) or does not end with its
    answer's one-hot; `name` names it in the errors."""
    names = list(action_names)
    unknown = [a for a in taken if a is not None and a not in names]
    if unknown:
        raise ValueError(f"taken holds {unknown[0]!r}; model {name} acts by {', '.join(names)}")
    if len(taken) != len(state):
        raise ValueError(f"taken has {len(taken)} entries for {len(state)} state rows")
    if not feeds or all(a is None for a in taken):
        return state
    state = np.array(state, dtype=np.float32)
    for row, action in zip(state, taken, strict=True):
        if action is not None:
            row[-len(names) :] = np.eye(len(names), dtype=np.float32)[names.index(action)]
    return state


def _frame_generator(frame: np.ndarray) -> torch.Generator:
    """A generator seeded by a frame's bytes (CRC-32): the same frame draws the same dropout masks."""
    return torch.Generator().manual_seed(zlib.crc32(np.ascontiguousarray(frame).data))


class Model:
    """A network and everything about it; `predict()` takes raw RGB uint8 frames."""

    backend = "torch"  # how it runs (`backends`): set by `backends.build` for the others

    def __init__(self, module: torch.nn.Module, spec: ModelSpec, version: str, name: str, precision: str = "auto",
                 device: str | torch.device = "cpu"):  # fmt: skip
        self.device = resolve_device(device)
        precision = resolve_precision(precision, self.device.type)  # `auto`: bf16 where native; refuses others
        self.module = module.to(self.device, memory_format=torch.channels_last)
        if precision == "bf16":
            _store_bf16(self.module)
        self.spec = spec
        self.version = version
        self.name = name
        self.precision = precision
        self.preprocess = PREPROCESSING[spec.preprocessing]
        self.frame_shape = (*spec.input_shape, 3)
        self.state_size = state_size(module)  # 0: a feed-forward network
        # frames to logits, or a recurrent network's frames to the features its memory reads (`backends`
        # may compile it)
        self.forward = self.module.encode if self.state_size else self.module

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], precision: str = "auto", device: str = "cpu") -> Model:
        """Load a model file (see `modelfile.load_model` for its errors)."""
        module, spec, version = load_model(path)
        name = os.path.splitext(os.path.basename(os.fspath(path)))[0]
        return cls(module, spec, version, name, precision, device)

    def info(self) -> dict[str, Any]:
        """What `model_info` reports."""
        return {
            "name": self.name,
            "version": self.version,
            "network": self.spec.network,
            "action_names": list(self.spec.action_names),
            "input_shape": list(self.frame_shape),
            "preprocessing": self.spec.preprocessing,
            "precision": self.precision,
            "backend": self.backend,
            "device": str(self.device),
            "training": self.spec.training,
            "world": self.spec.world,
            "state_size": self.state_size,
            # the state ends with the action the model answered, which its memory reads as the one taken
            "state_feeds_argmax": feeds_argmax(self.module),
        }

    def with_taken(self, state: np.ndarray, taken: list[str | None]) -> np.ndarray:
        """`state` (N, state_size) with row i's last action set to `taken[i]`, where the state carries the
        action taken (`state_feeds_argmax`: its last len(action_names) numbers are a one-hot of the model's
        answer, which its memory reads as the action taken): the action performed after the frame that made
        the row, where it was not the model's answer. None leaves a row as it is; a model whose state carries
        no action gets `state` back as it is. A name not in `action_names` is a `ValueError`."""
        return set_taken(state, taken, self.spec.action_names, feeds_argmax(self.module), self.name)

    def _input(self, frames: np.ndarray) -> torch.Tensor:
        """Raw frames (N, H, W, 3) uint8 as the network's input, preprocessed, channels last, on its device."""
        return self.preprocess(frames).contiguous(memory_format=torch.channels_last).to(self.device)

    def logits(self, frames: np.ndarray, state: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray | None]:
        """Raw outputs for a batch of frames (N, H, W, 3) uint8, and for a recurrent model the next state
        (N, state_size) float32 from `state` (None: every row starts a round; a feed-forward model ignores it)."""
        x = self._input(frames)
        with torch.inference_mode():
            with precision_context(self.precision, self.device.type):
                out = self.forward(x)
            if not self.state_size:
                return out.float(), None
            # the memory in fp32, as it was trained (`train_recurrent`)
            h = None if state is None else torch.as_tensor(np.asarray(state, dtype=np.float32)).to(self.device)
            logits, h = self.module.sequence(out.float()[:, None], h)
            return logits[:, 0], h.cpu().numpy()

    def predict(self, frames: np.ndarray, state: np.ndarray | None = None, keep_hidden: bool = False) -> Prediction:
        """Probabilities, entropies and argmax actions for a batch (and the next state: `logits`);
        `keep_hidden`: also a frame network's hidden layer, which `scores` reads."""
        hidden = None
        if keep_hidden and self.score_refusal([]) is None:
            x = self._input(frames)
            with torch.inference_mode(), precision_context(self.precision, self.device.type):
                hidden = self.module.hidden(x)
                # the torch backend's answer from the same activations (`forward` is `act(hidden(x))`)
                logits = (self.module.act(hidden) if self.forward is self.module else self.forward(x)).float()
            next_state = None
        else:
            logits, next_state = self.logits(frames, state)
        probs = torch.softmax(logits, dim=1).cpu().numpy()
        names = self.spec.action_names
        return Prediction(probs, entropy(probs), [names[i] for i in probs.argmax(axis=1)], next_state, hidden)

    def score_refusal(self, names: list[str]) -> str | None:
        """Why this model cannot give the scores `names` (None: it can): a recurrent network gives none,
        `disagreement` needs two or more heads, `bald` a dropout rate."""
        if self.state_size or not hasattr(self.module, "answers"):
            return f"model {self.name} ({self.spec.network}) gives no scores: they are a frame network's"
        if "disagreement" in names and self.module.heads < 2:
            return (f"disagreement is among a network's heads; model {self.name} has one (train it with the "
                    "recipe field heads = K, K >= 2)")  # fmt: skip
        if "bald" in names and self.module.dropout <= 0:
            return (f"bald draws dropout masks; model {self.name} has no dropout (train it with the recipe field "
                    "dropout = p, 0 < p < 1)")  # fmt: skip
        return None

    def scores(self, frames: np.ndarray, hidden: torch.Tensor, names: list[str], passes: int) -> dict[str, np.ndarray]:
        """The scores `names` (`SCORES`) of each frame (N,), from `hidden`, what `predict(frames,
        keep_hidden=True)` kept for them; `bald` over `passes` dropout masks. A `ValueError` says why a model
        cannot give them (`score_refusal`)."""
        refusal = self.score_refusal(names)
        if refusal:
            raise ValueError(refusal)
        module, out = self.module, {}
        with torch.inference_mode(), precision_context(self.precision, self.device.type):
            if "disagreement" in names:
                members = module.members(hidden).float().softmax(-1)
                out["disagreement"] = mutual_information(members.cpu().numpy())
            if "bald" in names:
                keep = 1.0 - module.dropout
                masks = torch.stack([
                    torch.bernoulli(torch.full((passes, hidden.shape[1]), keep), generator=_frame_generator(frame))
                    for frame in frames
                ]).to(self.device) / keep  # fmt: skip
                answers = module.answers(hidden, masks).float().softmax(-1)
                out["bald"] = mutual_information(answers.cpu().numpy())
        return out

    def warm_up(self, batch: int = 1) -> None:
        """One forward pass, so the first real request does not pay for lazy initialisation."""
        self.predict(np.zeros((batch, *self.frame_shape), dtype=np.uint8))
