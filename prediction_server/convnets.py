"""The frame networks' layers: convolutions, then fully connected, then logits (`networks` registers them).

The head may hold several members and a dropout rate, the hyperparameters that give a network's uncertainty
beyond its entropy (the `disagreement` and `bald` scores of `inference.Model.scores`):

- `heads` K > 1: K output layers on the shared hidden layer. In training mode `forward` returns every
  member's logits (N, K, outputs), each trained on its own loss over a bootstrap half of the samples
  (`train`); in eval mode it acts by their average policy, the log of the mean of their softmaxes (N, outputs).
  K = 1 is the plain network, its parameters named as they always were.
- `dropout` p > 0: dropout on the hidden layer, before the output layer(s), in training; at inference the
  network answers without it, and `answers(hidden, masks)` gives its answers under masks drawn by the caller
  (MC dropout).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class ConvNet(nn.Module):
    """Convolutional `features`, then fully connected `hidden` + ReLU, then `heads` × `outputs` logits."""

    def __init__(self, features: nn.Sequential, channels: int, height: int, width: int, outputs: int, hidden: int,
                 dropout: float = 0.0, heads: int = 1):  # fmt: skip
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout is a rate in [0, 1), got {dropout}")
        if int(heads) != heads or heads < 1:
            raise ValueError(f"heads is a count of output layers, at least 1, got {heads}")
        self.features = features
        self.outputs, self.heads, self.dropout = outputs, int(heads), float(dropout)
        with torch.no_grad():
            flat = self.features(torch.zeros(1, channels, height, width)).numel()
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(flat, hidden), nn.ReLU(), nn.Linear(hidden, outputs * self.heads)
        )
        self.drop = nn.Dropout(self.dropout)  # no parameters: a file of a network without it loads as it did

    def hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The hidden layer's activations (N, hidden), which the output layer(s) read."""
        return self.head[2](self.head[1](self.head[0](self.features(x))))

    def members(self, hidden: torch.Tensor) -> torch.Tensor:
        """Every member's logits (N, heads, outputs) from `hidden` (dropout applied in training mode only)."""
        return self.head[3](self.drop(hidden)).unflatten(-1, (self.heads, self.outputs))  # no fixed batch (ONNX)

    def answers(self, hidden: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """The network's answers (N, T, outputs) under T dropout masks (N, T, hidden) of 0 and 1/(1 - p): the log
        of its members' mean softmax (the logits themselves for one member) for each mask."""
        members = self.head[3](hidden[:, None] * masks).unflatten(-1, (self.heads, self.outputs))
        return mean_policy(list(members.unbind(2)))

    def act(self, hidden: torch.Tensor) -> torch.Tensor:
        """`forward` from the hidden layer's activations."""
        members = self.members(hidden)
        if self.heads == 1:
            return members[:, 0]
        return members if self.training else mean_policy(list(members.unbind(1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Logits (N, outputs); in training mode with several heads, every member's (N, heads, outputs)."""
        return self.act(self.hidden(x))


def mean_policy(logits: list[torch.Tensor]) -> torch.Tensor:
    """The members' average policy: the log of the mean of their softmaxes (…, outputs); a lone member's
    logits as they are."""
    if len(logits) == 1:
        return logits[0]
    return torch.stack([x.log_softmax(-1) for x in logits]).logsumexp(0) - math.log(len(logits))


class PaperCNN(ConvNet):
    """Table 1 of the paper; `channels` 1 (luminance) or 3 (RGB)."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 500,
                 dropout: float = 0.0, heads: int = 1):  # fmt: skip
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
        super().__init__(features, channels, height, width, outputs, hidden, dropout, heads)


class SmallCNN(ConvNet):
    """A smaller, faster network with strided convolutions."""

    def __init__(self, channels: int = 1, height: int = 90, width: int = 120, outputs: int = 3, hidden: int = 128,
                 dropout: float = 0.0, heads: int = 1):  # fmt: skip
        features = nn.Sequential(
            nn.Conv2d(channels, 16, 5, stride=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2),
            nn.ReLU(),
        )
        super().__init__(features, channels, height, width, outputs, hidden, dropout, heads)
