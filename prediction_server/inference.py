"""A loaded model ready to answer: preprocessing, precision, the forward pass, probabilities, entropy."""

from __future__ import annotations

import os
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

    def rows(self, start: int, stop: int) -> Prediction:
        """Rows `start` .. `stop - 1`."""
        state = None if self.state is None else self.state[start:stop]
        return Prediction(self.probs[start:stop], self.entropy[start:stop], self.actions[start:stop], state)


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

    def logits(self, frames: np.ndarray, state: np.ndarray | None = None) -> tuple[torch.Tensor, np.ndarray | None]:
        """Raw outputs for a batch of frames (N, H, W, 3) uint8, and for a recurrent model the next state
        (N, state_size) float32 from `state` (None: every row starts a round; a feed-forward model ignores it)."""
        x = self.preprocess(frames).contiguous(memory_format=torch.channels_last).to(self.device)
        with torch.inference_mode():
            with precision_context(self.precision, self.device.type):
                out = self.forward(x)
            if not self.state_size:
                return out.float(), None
            # the memory in fp32, as it was trained (`train_recurrent`)
            h = None if state is None else torch.as_tensor(np.asarray(state, dtype=np.float32)).to(self.device)
            logits, h = self.module.sequence(out.float()[:, None], h)
            return logits[:, 0], h.cpu().numpy()

    def predict(self, frames: np.ndarray, state: np.ndarray | None = None) -> Prediction:
        """Probabilities, entropies and argmax actions for a batch (and the next state: `logits`)."""
        logits, next_state = self.logits(frames, state)
        probs = torch.softmax(logits, dim=1).cpu().numpy()
        names = self.spec.action_names
        return Prediction(probs, entropy(probs), [names[i] for i in probs.argmax(axis=1)], next_state)

    def warm_up(self, batch: int = 1) -> None:
        """One forward pass, so the first real request does not pay for lazy initialisation."""
        self.predict(np.zeros((batch, *self.frame_shape), dtype=np.uint8))
