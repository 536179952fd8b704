"""`prediction-server export MODEL.safetensors --out MODEL.onnx`: one of our model files as an ONNX file of the
contract (`onnxmodel`), checked against the model it came from at fp32 before it is written."""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from prediction_server.inference import Model
from prediction_server.modelfile import ModelSpec, load_model
from prediction_server.networks import feeds_argmax, state_size
from prediction_server.onnxmodel import PREFIX, OnnxBytes, OnnxModel
from protocol.atomicfile import atomic_write

OPSET = 18


class _Recurrent(nn.Module):
    """`forward(frames, state) -> (logits, next_state)`: a recurrent network as the contract names it."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, frames: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.module(frames, state)


def onnx_bytes(path: str | os.PathLike[str]) -> tuple[bytes, Model]:
    """The ONNX file of the model file at `path` (float frames, preprocessed as the model's network does), and
    the model as it is served in fp32."""
    module, spec, version = load_model(path)
    name = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    data = module_onnx_bytes(module, spec, version, os.path.basename(os.fspath(path)))
    return data, Model(module, spec, version, name, "fp32", "cpu")


def module_onnx_bytes(module: nn.Module, spec: ModelSpec, version: str, source: str) -> bytes:
    """The ONNX file of network `module` of a model file (`spec`, `version`; `source` names the file in the
    metadata), as `onnx_bytes` writes it."""
    module.eval()
    channels = 1 if spec.preprocessing == "luminance" else 3
    frames = torch.zeros(2, channels, *spec.input_shape)
    batch = torch.export.Dim("batch", min=1, max=4096)
    quiet = logging.getLogger("torch.onnx")
    level, quiet.level = quiet.level, logging.ERROR  # its notes on what it did not need (torchvision's ops, ...)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if state_size(module):
            state = torch.zeros(2, state_size(module))
            program = torch.onnx.export(_Recurrent(module), (frames, state), input_names=["frames", "state"],
                                        output_names=["logits", "next_state"], opset_version=OPSET, dynamo=True,
                                        dynamic_shapes={"frames": {0: batch}, "state": {0: batch}},
                                        verbose=False)  # fmt: skip
        else:
            program = torch.onnx.export(module, (frames,), input_names=["frames"], output_names=["logits"],
                                        opset_version=OPSET, dynamo=True, dynamic_shapes={"x": {0: batch}},
                                        verbose=False)  # fmt: skip
    quiet.setLevel(level)
    proto = program.model_proto
    meta = {"action_names": ",".join(spec.action_names), "preprocessing": spec.preprocessing,
            "state_feeds_argmax": "true" if feeds_argmax(module) else "false",
            "training": json.dumps({"exported_from": source, "version": version,
                                    "network": spec.network, "command": spec.training.get("command")})}  # fmt: skip
    if spec.world is not None:
        meta["world"] = json.dumps(spec.world)
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = PREFIX + key, value
    return proto.SerializeToString()


def compare(model: Model, exported: OnnxModel, frames: np.ndarray, chunk: int = 16) -> dict[str, Any]:
    """The two on `frames` (N, H, W, 3) uint8 in order, `chunk` at a time, a recurrent model's state carried
    from chunk to chunk row by row (each row a round of its own): the largest probability difference, and the
    frames whose argmax differs."""
    worst, differ = 0.0, 0
    ours = theirs = None
    usable = len(frames) - len(frames) % chunk or len(frames)
    for i in range(0, usable, chunk):
        batch = frames[i : i + chunk]
        a, b = model.predict(batch, ours), exported.predict(batch, theirs)
        ours, theirs = a.state, b.state
        worst = max(worst, float(np.abs(a.probs - b.probs).max()))
        differ += int((a.probs.argmax(1) != b.probs.argmax(1)).sum())
    return {"frames": usable, "max_prob_difference": worst, "argmax_differs": differ}


def export_model(path: str | os.PathLike[str], out: str | os.PathLike[str], frames: np.ndarray | None = None,
                 tolerance: float = 1e-4) -> dict[str, Any]:  # fmt: skip
    """Write `out`, the ONNX file of the model file at `path`, after checking it against the model on `frames`
    (default: 256 frames of noise): a probability further than `tolerance` or another argmax is a `ValueError`
    and nothing is written. Returns the figures of the check and the file's version."""
    data, model = onnx_bytes(path)
    exported = OnnxModel(OnnxBytes(Path(out), data, ""))
    if frames is None:
        frames = np.random.default_rng(0).integers(0, 256, (256, *model.frame_shape), dtype=np.uint8)
    figures = compare(model, exported, frames)
    if figures["max_prob_difference"] > tolerance or figures["argmax_differs"]:
        raise ValueError(f"the export of {path} answers differently: {figures}")
    atomic_write(out, data)
    return {"model": os.fspath(out), "from": os.fspath(path), "bytes": len(data), **figures}
