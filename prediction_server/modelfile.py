"""Model files: one safetensors file per model, weights plus everything needed to use them.

The safetensors metadata holds one key, `activenav`, a JSON object:
`format`, `network` (a name in `networks.NETWORKS`), `hyperparameters`, `input_shape` [H, W],
`preprocessing`, `action_names` (the outputs, in order), `weights_dtype`, `training` (data set,
epochs, errors, the command that made it), and `world` (the simulator world its training frames came from:
version and camera; `null` for an untrained network; `{"version": 1}` read from files written before it
was recorded). Loading never unpickles anything. A model's `version` is the
first 12 hex digits of the SHA-256 of the file, so equal files have equal versions and any change shows.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import nn

from prediction_server.networks import DEFAULT_ACTIONS, NETWORKS, build_network
from protocol.atomicfile import atomic_write

FORMAT = "activenav-model-1"


class ModelFileError(Exception):
    """A model file is missing, truncated, foreign or does not fit its network; the message names it."""


@dataclass
class ModelSpec:
    """What a model file says about its network."""

    network: str
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    input_shape: tuple[int, int] = (90, 120)  # the default camera's frames (H, W); training reads the data's
    action_names: tuple[str, ...] = DEFAULT_ACTIONS
    training: dict[str, Any] = field(default_factory=dict)
    # the world of its training frames; None for an untrained network, which fits any world
    world: dict[str, Any] | None = field(default_factory=lambda: {"version": 1})

    @property
    def preprocessing(self) -> str:
        """The network's preprocessing name."""
        return NETWORKS[self.network].preprocessing

    def build(self) -> nn.Module:
        """A fresh network of this spec."""
        h, w = self.input_shape
        return build_network(self.network, height=h, width=w, outputs=len(self.action_names), **self.hyperparameters)


def save_model(path: str | os.PathLike[str], module: nn.Module, spec: ModelSpec, dtype: str = "float32") -> str:
    """Write a model file atomically (temp file, then rename); returns its version."""
    if dtype not in ("float32", "float16", "bfloat16"):
        raise ValueError(f"weights dtype {dtype!r} is not float32, float16 or bfloat16")
    torch_dtype = getattr(torch, dtype)
    tensors = {k: v.detach().to("cpu", torch_dtype).contiguous() for k, v in module.state_dict().items()}
    meta = {
        "format": FORMAT,
        "network": spec.network,
        "hyperparameters": spec.hyperparameters,
        "input_shape": list(spec.input_shape),
        "preprocessing": spec.preprocessing,
        "action_names": list(spec.action_names),
        "weights_dtype": dtype,
        "training": spec.training,
        "world": spec.world,
    }
    data = save_tensors(tensors, metadata={"activenav": json.dumps(meta)})
    atomic_write(path, data)
    return version_of(data)


def version_of(data: bytes) -> str:
    """A model's version: the first 12 hex digits of its file's SHA-256."""
    return hashlib.sha256(data).hexdigest()[:12]


def _read_metadata(path: Path, data: bytes) -> dict[str, Any]:
    if len(data) < 8:
        raise ModelFileError(f"{path} is truncated ({len(data)} bytes): not a model file")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > len(data) - 8 or header_len > 100_000_000:
        raise ModelFileError(f"{path} is truncated or not a safetensors file (header of {header_len} bytes)")
    try:
        header = json.loads(data[8 : 8 + header_len])
        meta = json.loads(header["__metadata__"]["activenav"])
    except (ValueError, KeyError, TypeError):
        raise ModelFileError(f"{path} is not an ActiveNav model file (no activenav metadata)") from None
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path} has format {meta.get('format')!r}; this server reads {FORMAT!r}")
    return meta


def load_model(path: str | os.PathLike[str]) -> tuple[nn.Module, ModelSpec, str]:
    """Read a model file: the network in eval mode (float32 weights), its spec, its version."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelFileError(f"model file {path} does not exist") from None
    except OSError as exc:
        raise ModelFileError(f"model file {path} cannot be read: {exc.strerror}") from None
    meta = _read_metadata(path, data)
    if meta["network"] not in NETWORKS:
        raise ModelFileError(f"{path} names network {meta['network']!r}, unknown here; known: {sorted(NETWORKS)}")
    spec = ModelSpec(
        network=meta["network"],
        hyperparameters=dict(meta.get("hyperparameters", {})),
        input_shape=tuple(meta["input_shape"]),
        action_names=tuple(meta["action_names"]),
        training=dict(meta.get("training", {})),
        world=meta.get("world", {"version": 1}),
    )
    try:
        tensors = load_tensors(data)
    except Exception as exc:
        raise ModelFileError(f"{path} is truncated or corrupt: {exc}") from None
    try:
        module = spec.build()
    except (KeyError, TypeError) as exc:
        raise ModelFileError(f"{path}: cannot build its network: {exc}") from None
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    wrong = [k for k in expected if k in tensors and tensors[k].shape != expected[k].shape]
    if missing or extra or wrong:
        detail = "; ".join(
            part
            for part in (
                f"missing {missing}" if missing else "",
                f"unexpected {extra}" if extra else "",
                ", ".join(f"{k} is {tuple(tensors[k].shape)}, expected {tuple(expected[k].shape)}" for k in wrong),
            )
            if part
        )
        raise ModelFileError(f"{path} does not fit network {spec.network!r}: {detail}")
    module.load_state_dict({k: v.to(torch.float32) for k, v in tensors.items()})
    module.eval()
    return module, spec, version_of(data)
