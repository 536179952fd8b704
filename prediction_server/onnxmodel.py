"""ONNX model files: a network from any framework, served like ours (ONNX Runtime, the `onnx` extra).

The contract (PROTOCOL.md, "Model files"):

| | name | type and shape |
|---|---|---|
| input | `frames` | uint8 (N, H, W, 3), the frames as agents send them; or float32 (N, C, H, W) |
| | | preprocessed as `activenav.preprocessing` says (`luminance`: C = 1, `rgb`: C = 3; in [0, 1]) |
| input, a memory | `state` | float32 (N, S), zeros at a round's first frame |
| output | `logits` or `probs` | float32 (N, A), in the order of `activenav.action_names` |
| output, a memory | `next_state` | float32 (N, S) |

Metadata properties (`metadata_props`): `activenav.action_names` (comma-separated, required),
`activenav.preprocessing` (required for float frames), `activenav.world` (JSON; absent: fits any world),
`activenav.state_feeds_argmax` (`true` where the state ends with a one-hot of the model's answer, as
`rgb_gru_track`'s), `activenav.training` (JSON, shown by `model_info`). The server keeps no state: it
travels with the frames, as for our own models.

Reading is safe as for safetensors: a regular file of bounded size; external data only inside the models
directory; operator domains the standard ones (or functions the file defines itself); the graph's inputs and
outputs checked against the contract, then run once, before it serves. A bad file is a `ModelFileError`.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prediction_server.modelfile import ACTION_VOCABULARY, MAX_MODEL_BYTES, ModelFileError, read_file_bytes
from prediction_server.preprocess import PREPROCESSING

STANDARD_DOMAINS = ("", "ai.onnx", "ai.onnx.ml")
PREFIX = "activenav."


@dataclass
class OnnxSpec:
    """What an ONNX file says about itself, as `ModelSpec` says it of ours."""

    action_names: tuple[str, ...]
    input_shape: tuple[int, int]
    preprocessing: str  # "uint8" (the model takes raw frames) or a name of `PREPROCESSING`
    world: dict[str, Any] | None
    training: dict[str, Any] = field(default_factory=dict)
    network: str = "onnx"
    feeds_argmax: bool = False


@dataclass(frozen=True)
class OnnxBytes:
    """An ONNX file read and checked without running it: its path, its bytes (external data folded in)."""

    path: Path
    data: bytes
    version: str


def _import_onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise ModelFileError("serving an ONNX file needs the onnx extra: pip install -e '.[onnx]'") from None
    return onnx


def read_onnx_bytes(path: str | os.PathLike[str], models_dir: str | os.PathLike[str] | None = None,
                    max_bytes: int = MAX_MODEL_BYTES) -> OnnxBytes:  # fmt: skip
    """The file read and checked (the module docstring): size, external data, operator domains. The graph's
    inputs and outputs are checked when it is built (`OnnxModel`)."""
    onnx = _import_onnx()
    from onnx import external_data_helper

    path = Path(path)
    data = read_file_bytes(path, max_bytes)
    try:
        proto = onnx.load_model_from_string(data)
    except Exception as exc:  # a protobuf of anything else
        raise ModelFileError(f"{path} is not an ONNX file: {type(exc).__name__}") from None
    local = {f.domain for f in proto.functions}
    allowed = set(STANDARD_DOMAINS) | local
    custom = sorted({o.domain for o in proto.opset_import} - allowed)
    custom += sorted({n.domain for n in _nodes(proto.graph, proto)} - allowed - set(custom))
    if custom:
        raise ModelFileError(f"{path} uses the custom operator domain {custom[0]!r}: only the standard ONNX "
                             "operators are served")  # fmt: skip
    external = [t for t in _tensors(proto) if external_data_helper.uses_external_data(t)]
    if external:
        root = Path(models_dir or path.parent).resolve()
        total = len(data)
        for tensor in external:
            location = {e.key: e.value for e in tensor.external_data}.get("location", "")
            target = (path.parent / location).resolve()
            if not location or os.path.isabs(location) or os.path.commonpath([target, root]) != str(root):
                raise ModelFileError(f"{path}: tensor {tensor.name!r} keeps its data at {location!r}, outside the "
                                     f"models directory {root}")  # fmt: skip
            total += len(read_file_bytes(target, max_bytes))
            if total > max_bytes:
                raise ModelFileError(f"{path} and its external data are more than the {max_bytes} bytes allowed")
        external_data_helper.load_external_data_for_model(proto, str(path.parent))
        data = proto.SerializeToString()
    return OnnxBytes(path, data, hashlib.sha256(data).hexdigest()[:12])


def _tensors(proto: Any) -> list[Any]:
    """Every tensor of the file: each graph's initializers and the nodes' tensor attributes."""
    graphs, out = [proto.graph], []
    for node in _nodes(proto.graph, proto):
        graphs += [a.g for a in node.attribute if a.HasField("g")] + [s for a in node.attribute for s in a.graphs]
        out += [a.t for a in node.attribute if a.HasField("t")] + [t for a in node.attribute for t in a.tensors]
    return out + [t for g in graphs for t in g.initializer]


def _nodes(graph: Any, proto: Any) -> list[Any]:
    """Every node of `graph`, of its subgraphs (loops, branches) and of the file's own functions."""
    out, stack = [], [graph]
    while stack:
        g = stack.pop()
        for node in g.node:
            out.append(node)
            stack += [a.g for a in node.attribute if a.HasField("g")] + [s for a in node.attribute for s in a.graphs]
    return out + [n for f in proto.functions for n in f.node]


class OnnxModel:
    """An ONNX file served as `inference.Model` serves ours: `predict` takes raw RGB uint8 frames."""

    backend = "onnx"

    def __init__(self, raw: OnnxBytes, threads: int | None = None) -> None:
        import onnxruntime

        onnx = _import_onnx()
        proto = onnx.load_model_from_string(raw.data)
        meta = {p.key: p.value for p in proto.metadata_props}
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        try:
            self.session = onnxruntime.InferenceSession(raw.data, options, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise ModelFileError(f"{raw.path}: ONNX Runtime cannot run it: {str(exc)[:300]}") from None
        self.path = raw.path
        self.name, self.version = raw.path.stem, raw.version
        self.precision, self.device = "fp32", torch.device("cpu")
        self.spec = self._contract(meta)  # also its frame shape, preprocessing and state size

    def _contract(self, meta: dict[str, str]) -> OnnxSpec:
        """The file's inputs, outputs and metadata checked against the contract; its spec."""
        where = str(self.path)
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if "frames" not in inputs or set(inputs) - {"frames", "state"}:
            raise ModelFileError(f"{where}: inputs {sorted(inputs)}; the contract's are frames (and state)")
        heads = [n for n in ("logits", "probs") if n in outputs]
        if len(heads) != 1:
            raise ModelFileError(f"{where}: outputs {sorted(outputs)}; the contract wants logits or probs")
        self.head = heads[0]
        if ("state" in inputs) != ("next_state" in outputs):
            raise ModelFileError(f"{where}: a memory has the input state and the output next_state, both")
        names = tuple(a.strip() for a in meta.get(PREFIX + "action_names", "").split(",") if a.strip())
        if (
            not 2 <= len(names) <= len(ACTION_VOCABULARY)
            or len(set(names)) != len(names)
            or not set(names) <= set(ACTION_VOCABULARY)
        ):
            raise ModelFileError(f"{where}: metadata activenav.action_names {names!r} are not distinct names of "
                                 f"{list(ACTION_VOCABULARY)}")  # fmt: skip
        frames = inputs["frames"]
        shape = list(frames.shape)
        if frames.type == "tensor(uint8)":
            preprocessing, size = "uint8", shape[1:3]
            if len(shape) != 4 or shape[3] != 3:
                raise ModelFileError(f"{where}: uint8 frames of shape {shape}; the contract's are (N, H, W, 3)")
        elif frames.type == "tensor(float)":
            preprocessing = meta.get(PREFIX + "preprocessing", "")
            channels = {"luminance": 1, "rgb": 3}.get(preprocessing)
            if channels is None or len(shape) != 4 or shape[1] != channels:
                raise ModelFileError(f"{where}: float frames of shape {shape} with activenav.preprocessing "
                                     f"{preprocessing!r}; the contract's are (N, 1, H, W) luminance or (N, 3, H, W) "
                                     "rgb")  # fmt: skip
            size = shape[2:4]
        else:
            raise ModelFileError(f"{where}: frames of type {frames.type}; the contract's are uint8 or float")
        if not all(isinstance(v, int) and 8 <= v <= 1024 for v in size):
            raise ModelFileError(f"{where}: frames of {size[0]}×{size[1]} pixels (fixed sides of 8 to 1024 wanted)")
        self.state_size = 0
        if "state" in inputs:
            width = inputs["state"].shape[-1] if inputs["state"].shape else None
            if not isinstance(width, int) or width < 1 or list(outputs["next_state"].shape)[-1:] != [width]:
                raise ModelFileError(f"{where}: state {inputs['state'].shape} and next_state "
                                     f"{outputs['next_state'].shape}: the same fixed width S wanted")  # fmt: skip
            self.state_size = width
        try:
            world = json.loads(meta[PREFIX + "world"]) if PREFIX + "world" in meta else None
            training = json.loads(meta.get(PREFIX + "training", "{}"))
        except ValueError:
            raise ModelFileError(f"{where}: activenav.world or activenav.training is not JSON") from None
        spec = OnnxSpec(names, (size[0], size[1]), preprocessing, world if isinstance(world, dict) else None,
                        training if isinstance(training, dict) else {},
                        feeds_argmax=meta.get(PREFIX + "state_feeds_argmax") == "true")  # fmt: skip
        self.frame_shape = (*spec.input_shape, 3)
        self.preprocess = None if preprocessing == "uint8" else PREPROCESSING[preprocessing]
        probs, _ = self._run(np.zeros((1, *self.frame_shape), np.uint8), None)
        if probs.shape != (1, len(names)):
            raise ModelFileError(f"{where}: answers {probs.shape[1:]} numbers a frame for {len(names)} actions")
        return spec

    def _run(self, frames: np.ndarray, state: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Probabilities (N, A) and the next state for raw frames (N, H, W, 3) uint8."""
        x = np.ascontiguousarray(frames) if self.preprocess is None else self.preprocess(frames).numpy()
        feeds = {"frames": x}
        if self.state_size:
            feeds["state"] = np.zeros((len(frames), self.state_size), np.float32) if state is None else (
                np.asarray(state, np.float32))  # fmt: skip
        names = [self.head, "next_state"] if self.state_size else [self.head]
        out = self.session.run(names, feeds)
        scores = np.asarray(out[0], np.float64)
        if self.head == "logits":
            scores = np.exp(scores - scores.max(axis=1, keepdims=True))
        probs = (scores / scores.sum(axis=1, keepdims=True)).astype(np.float32)
        return probs, (np.asarray(out[1], np.float32) if self.state_size else None)

    def predict(self, frames: np.ndarray, state: np.ndarray | None = None, keep_hidden: bool = False) -> Any:
        """Probabilities, entropies and argmax actions for a batch (and the next state), as `Model.predict` (an
        ONNX graph keeps no hidden layer: it gives no scores)."""
        from prediction_server.inference import Prediction, entropy

        probs, next_state = self._run(frames, state)
        names = self.spec.action_names
        return Prediction(probs, entropy(probs), [names[i] for i in probs.argmax(axis=1)], next_state)

    def score_refusal(self, names: list[str]) -> str:
        """Why it gives no uncertainty scores (`Model.scores`)."""
        return (f"model {self.name} runs as an ONNX graph (backend {self.backend}): it gives no scores (they need a "
                "frame network's heads or dropout, served with --backend torch)")  # fmt: skip

    def with_taken(self, state: np.ndarray, taken: list[str | None]) -> np.ndarray:
        """As `Model.with_taken`: where the state ends with the model's answer, the action taken instead."""
        from prediction_server.inference import set_taken

        return set_taken(state, taken, self.spec.action_names, self.spec.feeds_argmax, self.name)

    def info(self) -> dict[str, Any]:
        """What `model_info` reports."""
        return {"name": self.name, "version": self.version, "network": self.spec.network, "format": "onnx",
                "action_names": list(self.spec.action_names), "input_shape": list(self.frame_shape),
                "preprocessing": self.spec.preprocessing, "precision": self.precision, "backend": self.backend,
                "device": "cpu",
                "training": self.spec.training, "world": self.spec.world, "state_size": self.state_size,
                "state_feeds_argmax": self.spec.feeds_argmax}  # fmt: skip

    def warm_up(self, batch: int = 1) -> None:
        """One run (the contract check ran one already)."""
        self.predict(np.zeros((batch, *self.frame_shape), dtype=np.uint8))
