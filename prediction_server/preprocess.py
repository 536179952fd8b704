"""Preprocessing belongs to the model: clients always send raw RGB uint8 frames (N, H, W, 3)."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch

from prediction_server.config import PRECISIONS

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


def native_bf16(device_type: str) -> bool:
    """Whether `device_type` computes in bfloat16 natively: a CUDA device that supports it, or a CPU with AMX
    or AVX-512 BF16. Elsewhere (AVX2 CPUs) bf16 is emulated: 5-10x slower than fp32 in inference and 10-14x in
    training on an AVX2 EPYC (BENCHMARKS.md), where an AMX CPU runs it about twice as fast as fp32."""
    if device_type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device_type == "cpu":  # torch.cpu's probes are private: a torch without them gets fp32
        probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
        return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)
    return False


def resolve_precision(precision: str, device_type: str = "cpu") -> str:
    """`bf16` or `fp32` as asked, or for `auto` bf16 where `device_type` runs it natively (`native_bf16`),
    else fp32; a `ValueError` names anything else."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r} is not one of {PRECISIONS}")
    if precision == "auto":
        return "bf16" if native_bf16(device_type) else "fp32"
    return precision


def precision_context(precision: str, device_type: str = "cpu") -> contextlib.AbstractContextManager[Any]:
    """The one place precision is spelt: `bf16` is autocast to bfloat16 on `device_type` (AMX CPUs run it about
    twice as fast as fp32; CPUs without native bf16 many times slower: see `resolve_precision`), `fp32` leaves
    the forward pass as it is, `auto` is resolved first. Used by inference, training and the bench."""
    if resolve_precision(precision, device_type) == "bf16":  # it refuses anything but auto, bf16 and fp32
        return torch.autocast(device_type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
