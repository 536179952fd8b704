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
import stat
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
    module = NETWORKS[spec.network].module if spec.network in NETWORKS else None
    if module and module != "prediction_server.networks":  # a plug-in's: what `--import` brings it back with
        meta["module"] = module
    data = save_tensors(tensors, metadata={"activenav": json.dumps(meta)})
    atomic_write(path, data)
    return version_of(data)


def version_of(data: bytes) -> str:
    """A model's version: the first 12 hex digits of its file's SHA-256."""
    return hashlib.sha256(data).hexdigest()[:12]


MAX_MODEL_BYTES = 512 * 2**20  # the largest model file read (the paper's CNN is 12.7 MB)
MAX_HEADER_BYTES = 1 * 2**20  # safetensors header (tensor table and metadata)
MAX_INPUT_SIDE = 1024  # frames of at most 1024 × 1024
ACTION_VOCABULARY = ("forward", "backward", "turn_left", "turn_right")  # the simulator's actions


def _read_metadata(path: Path, data: bytes) -> dict[str, Any]:
    if len(data) < 8:
        raise ModelFileError(f"{path} is truncated ({len(data)} bytes): not a model file")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > len(data) - 8 or header_len > MAX_HEADER_BYTES:
        raise ModelFileError(f"{path} is truncated or not a safetensors file (header of {header_len} bytes)")
    try:
        header = json.loads(data[8 : 8 + header_len])
        meta = json.loads(header["__metadata__"]["activenav"])
    except (ValueError, KeyError, TypeError, RecursionError):
        raise ModelFileError(f"{path} is not an ActiveNav model file (no activenav metadata)") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else meta
        raise ModelFileError(f"{path} has format {got!r}; this server reads {FORMAT!r}")
    return meta


def read_file_bytes(path: Path, max_bytes: int) -> bytes:
    """The file's bytes: a regular file (not a FIFO or a device) of at most `max_bytes`, checked before reading."""
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ModelFileError(f"model file {path} does not exist") from None
    except (OSError, ValueError) as exc:  # ValueError: a path with a NUL byte
        raise ModelFileError(f"model file {path} cannot be read: {getattr(exc, 'strerror', None) or exc}") from None
    if not stat.S_ISREG(info.st_mode):
        raise ModelFileError(f"model file {path} is not a regular file")
    if info.st_size > max_bytes:
        raise ModelFileError(f"model file {path} is {info.st_size} bytes, more than the {max_bytes} allowed")
    try:
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise ModelFileError(f"model file {path} cannot be read: {exc.strerror}") from None
    if len(data) > max_bytes:
        raise ModelFileError(f"model file {path} grew past the {max_bytes} bytes allowed while it was read")
    return data


def _spec(path: Path, meta: dict[str, Any]) -> ModelSpec:
    """The spec a file's metadata describes, every field checked before anything is allocated."""
    if meta.get("network") not in NETWORKS:
        module = meta.get("module")
        needs = f"--import {module}" if isinstance(module, str) else "--import MODULE, the module that registers it"
        raise ModelFileError(f"{path} names network {meta.get('network')!r}, which is not registered here: start "
                             f"the command with {needs} (register_network); registered: "
                             f"{', '.join(sorted(NETWORKS))}")  # fmt: skip
    shape = meta.get("input_shape")
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(isinstance(v, int) and 8 <= v <= MAX_INPUT_SIDE for v in shape)):  # fmt: skip
        raise ModelFileError(f"{path}: input_shape {shape!r} is not [H, W] with sides 8..{MAX_INPUT_SIDE}")
    actions = meta.get("action_names")
    if (not isinstance(actions, list) or not 2 <= len(actions) <= len(ACTION_VOCABULARY)
            or len(set(actions)) != len(actions) or not set(actions) <= set(ACTION_VOCABULARY)):  # fmt: skip
        raise ModelFileError(f"{path}: action_names {actions!r} are not distinct names from {list(ACTION_VOCABULARY)}")
    hyper = meta.get("hyperparameters", {})
    defaults = NETWORKS[meta["network"]].defaults
    if not isinstance(hyper, dict) or not set(hyper) <= set(defaults):
        raise ModelFileError(f"{path}: hyperparameters {hyper!r}; network {meta['network']!r} has {sorted(defaults)}")
    for key, value in hyper.items():
        if type(value) is not type(defaults[key]) or (isinstance(value, int) and not 1 <= value <= 1_000_000):
            raise ModelFileError(f"{path}: hyperparameter {key}={value!r} is not a {type(defaults[key]).__name__} "
                                 "in range")  # fmt: skip
    training, world = meta.get("training", {}), meta.get("world", {"version": 1})
    if not isinstance(training, dict) or not (world is None or isinstance(world, dict)):
        raise ModelFileError(f"{path}: training or world metadata is not an object")
    return ModelSpec(meta["network"], dict(hyper), (shape[0], shape[1]), tuple(actions), dict(training), world)


@dataclass
class ModelData:
    """A model file read and checked, not yet built: its spec, float32 weights and version."""

    spec: ModelSpec
    tensors: dict[str, torch.Tensor]
    version: str


@dataclass(frozen=True)
class ModelBytes:
    """A model file read and its metadata checked, its tensors not yet decoded (`read_model_bytes`)."""

    path: Path
    data: bytes
    spec: ModelSpec


def read_model_bytes(path: str | os.PathLike[str], max_bytes: int = MAX_MODEL_BYTES) -> ModelBytes:
    """The file's bytes and its spec: a regular file of at most `max_bytes` whose ActiveNav metadata has every
    field in range. No torch: the prediction server reads on a thread of its own, under a deadline (a slow
    disk or a FIFO stalls no batch); `check_model` then decodes the weights on the inference thread."""
    path = Path(path)
    data = read_file_bytes(path, max_bytes)
    return ModelBytes(path, data, _spec(path, _read_metadata(path, data)))


def check_model(raw: ModelBytes) -> ModelData:
    """The weights of a read file, checked: names and shapes exactly the network's (compared with a network
    built on the meta device, which allocates nothing), floating point, all finite.

    This runs torch operations: call it on the thread that will run the model. A second thread that runs
    torch gets its own OpenMP team, and with more team threads than cores GNU OpenMP stops spinning between
    parallel regions: the paper's CNN then ran a batch of 16 about 30 % slower on the thread that served it.
    """
    path, data, spec = raw.path, raw.data, raw.spec
    try:
        tensors = load_tensors(data)
    except Exception as exc:
        raise ModelFileError(f"{path} is truncated or corrupt: {exc}") from None
    try:
        with torch.device("meta"):
            expected = spec.build().state_dict()
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ModelFileError(f"{path}: cannot build its network: {exc}") from None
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
    weights = {}
    for name, tensor in tensors.items():
        if not tensor.is_floating_point():
            raise ModelFileError(f"{path}: weight {name} is {tensor.dtype}, not floating point")
        weights[name] = tensor.to(torch.float32)
        if not bool(torch.isfinite(weights[name]).all()):
            raise ModelFileError(f"{path}: weight {name} holds NaN or infinite values")
    return ModelData(spec, weights, version_of(data))


def read_model_file(path: str | os.PathLike[str], max_bytes: int = MAX_MODEL_BYTES) -> ModelData:
    """Read and check a model file without building its network: `read_model_bytes`, then `check_model`
    (on this thread). Every failure is a `ModelFileError` naming the file."""
    return check_model(read_model_bytes(path, max_bytes))


def build_model(model: ModelData) -> nn.Module:
    """The network of a checked model file, its weights loaded, in eval mode."""
    module = model.spec.build()
    module.load_state_dict(model.tensors)
    return module.eval()


def load_model(path: str | os.PathLike[str], max_bytes: int = MAX_MODEL_BYTES) -> tuple[nn.Module, ModelSpec, str]:
    """Read a model file (`read_model_file`, its errors) and build it: the network in eval mode (float32
    weights), its spec, its version."""
    model = read_model_file(path, max_bytes)
    return build_model(model), model.spec, model.version
