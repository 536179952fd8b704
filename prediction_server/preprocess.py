"""Preprocessing belongs to the model: clients always send raw RGB uint8 frames (N, H, W, 3)."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch

LUMINANCE = torch.tensor([0.2126, 0.7152, 0.0722], dtype=torch.float32) / 255.0


def _tensor(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    # Frames decoded from a message are read-only views of its bytes; torch wants writable memory.
    if isinstance(frames, np.ndarray) and not frames.flags.writeable:
        frames = frames.copy()
    return torch.as_tensor(frames)


def luminance(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 → (N, 1, H, W) float32 in [0, 1]: 0.2126 R + 0.7152 G + 0.0722 B."""
    x = _tensor(frames)
    return (x.to(torch.float32) @ LUMINANCE).unsqueeze(1)


def rgb(frames: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 → (N, 3, H, W) float32 in [0, 1]."""
    x = _tensor(frames)
    return x.permute(0, 3, 1, 2).to(torch.float32) / 255.0


PREPROCESSING = {"luminance": luminance, "rgb": rgb}


def precision_context(precision: str, device_type: str = "cpu") -> contextlib.AbstractContextManager[Any]:
    """The one place precision is spelt: `bf16` is autocast to bfloat16 on `device_type` (AMX/AVX-512 CPUs run
    it about twice as fast here), `fp32` leaves the forward pass as it is. Used by inference, training and the
    bench."""
    if precision == "bf16":
        return torch.autocast(device_type, dtype=torch.bfloat16)
    if precision == "fp32":
        return contextlib.nullcontext()
    raise ValueError(f"precision {precision!r} is not bf16 or fp32")
