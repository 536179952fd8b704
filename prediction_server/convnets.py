"""The frame networks' layers: convolutions, then fully connected, then logits (`networks` registers them)."""

from __future__ import annotations

import torch
from torch import nn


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
