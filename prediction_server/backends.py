"""How a model of ours runs: the backends, the machine they run on, and the gate `--backend auto` trusts.

| backend | what runs |
|---|---|
| `torch` | the network in torch, eager, channels-last, in the precision asked (`auto`: bf16 where native) |
| `compile` | the same through `torch.compile` (inductor: fused convolutions), one dynamic-batch graph |
| `onnx` | the network exported (`prediction-server export`), fp32, in ONNX Runtime |
| `int8` | that export statically quantised by ONNX Runtime (QDQ: int8 weights per channel, uint8 |
| | activations), calibrated on teacher frames (`serve --calibration`); derived at load, never written |

A backend other than `torch` is only worth serving where it is faster *and* answers as the fp32 model does.
`agent-client gate` measures both on the machine at hand (argmax agreement on held-out frames, success on
paired rounds, served frames/s) and writes the result to `MODELS_DIR/gates/NAME.json`, one entry per model
version and CPU (`cpu_key`; the file's format: `protocol.gates`). `serve --backend auto` reads that entry
and serves what `protocol.gates.choose` picks: torch, unless another backend that passed served at least
10 % faster; with no entry for this model and CPU it serves `torch`, as before.
"""

from __future__ import annotations

import os
import platform
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prediction_server.config import BACKENDS
from prediction_server.inference import Model
from prediction_server.onnxmodel import OnnxBytes, OnnxModel
from protocol.gates import read_entry

CPU_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")
"""The instruction sets that decide which backend wins: a gate measured on one CPU holds for another with the
same model name, flags and cores."""
CALIBRATION_FRAMES = 256


def cpu_key() -> str:
    """This machine's CPU as the gates key it: model name, the `CPU_FLAGS` it has, and the cores torch uses."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    name = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    have = [f for f in CPU_FLAGS if f in flags]
    return f"{name} | {' '.join(have) or 'no avx'} | {torch.get_num_threads()} threads"


def gate_entry(models_dir: str | os.PathLike[str], name: str, version: str, cpu: str | None = None) -> dict | None:
    """The gate's entry for model `name` at `version` on `cpu` (default: this one), or None (`protocol.gates`)."""
    return read_entry(models_dir, name, version, cpu or cpu_key())


def build(module: torch.nn.Module, spec: Any, version: str, name: str, backend: str, precision: str = "auto",
          device: str | torch.device = "cpu", calibration: np.ndarray | None = None) -> Model | OnnxModel:  # fmt: skip
    """Model `name` (its network `module`, `spec` and `version`) on `backend`, warmed up. `int8` needs
    `calibration`, teacher frames (N, H, W, 3) uint8; `onnx` and `int8` run on the CPU in fp32 and int8."""
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend in ("onnx", "int8"):
        from prediction_server.export import module_onnx_bytes

        data = module_onnx_bytes(module, spec, version, name)
        if backend == "int8":
            if calibration is None or len(calibration) == 0:
                raise ValueError("the int8 backend needs calibration frames (serve --calibration DATASET)")
            data = quantise(data, Model(module, spec, version, name, "fp32", "cpu"), calibration)
        model: Model | OnnxModel = OnnxModel(OnnxBytes(Path(f"{name}.onnx"), data, version))
        model.name, model.backend, model.spec.network = name, backend, spec.network
        if backend == "int8":
            model.precision = "int8"
    else:
        model = Model(module, spec, version, name, precision, device)
        if backend == "compile":
            model.forward = torch.compile(model.forward, dynamic=True)
        model.backend = backend
    model.warm_up()
    model.warm_up(2)  # a second batch size: a compiled graph turns dynamic here, once
    return model


def calibration_frames(dataset: str | os.PathLike[str], count: int = CALIBRATION_FRAMES) -> np.ndarray:
    """`count` frames spread evenly over the data set `dataset` (a directory `agent-client collect` wrote)."""
    from protocol.dataset import load_dataset

    samples, _ = load_dataset(dataset)
    if len(samples) == 0:
        raise ValueError(f"data set {dataset} holds no frames")
    return samples.frames[np.linspace(0, len(samples) - 1, min(count, len(samples))).astype(int)]


def quantise(data: bytes, model: Model, calibration: np.ndarray, batch: int = 16) -> bytes:
    """The fp32 ONNX graph `data` of `model`, statically quantised on `calibration` frames (the first
    `CALIBRATION_FRAMES`), as ONNX Runtime's `quantize_static` does it (QDQ, per-channel int8 weights)."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    frames = np.asarray(calibration[:CALIBRATION_FRAMES], dtype=np.uint8)

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.starts = iter(range(0, len(frames), batch))

        def get_next(self) -> dict[str, np.ndarray] | None:
            start = next(self.starts, None)
            if start is None:
                return None
            x = model.preprocess(frames[start : start + batch]).numpy()
            feeds = {"frames": x}
            if model.state_size:
                feeds["state"] = np.zeros((len(x), model.state_size), np.float32)
            return feeds

    with tempfile.TemporaryDirectory() as tmp:
        source, prepared, out = (os.path.join(tmp, f) for f in ("fp32.onnx", "pre.onnx", "int8.onnx"))
        Path(source).write_bytes(data)
        quant_pre_process(source, prepared)
        quantize_static(prepared, out, Reader(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, per_channel=True)  # fmt: skip
        return Path(out).read_bytes()
