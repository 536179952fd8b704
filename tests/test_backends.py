"""Backends (`prediction_server.backends`): int8 and ONNX Runtime answer as the fp32 model does, the gate
measures them against it and `serve --backend auto` serves what it chose, and never a backend that failed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from agent_client.launcher import start_predictor, stop_process
from agent_client.links import PredictorLink
from prediction_server.backends import build, cpu_key
from prediction_server.inference import Model
from prediction_server.modelfile import load_model
from protocol.gates import choose
from tests.test_onnx import teacher_frames

ROOT = Path(__file__).resolve().parents[1]


def test_the_choice_is_the_fastest_backend_that_passed() -> None:
    entry = {"backends": {"torch:fp32": {"frames_per_s": 900, "passed": True},
                          "torch:bf16": {"frames_per_s": 1500, "passed": True},
                          "int8:int8": {"frames_per_s": 3000, "passed": False},  # faster, but answers otherwise
                          "compile:bf16": {"error": "no compiler", "passed": False}}}  # fmt: skip
    assert choose(entry) == ("torch", "bf16")
    entry["backends"]["int8:int8"]["passed"] = True
    assert choose(entry) == ("int8", "int8")
    assert choose(entry, exclude=("int8",)) == ("torch", "bf16")  # int8 without calibration frames
    entry["backends"]["compile:bf16"] = {"frames_per_s": 1600, "passed": True}  # 7 % faster: within the noise
    assert choose(entry, exclude=("int8",)) == ("torch", "bf16")
    entry["backends"]["compile:bf16"]["frames_per_s"] = 1700  # 13 % faster
    assert choose(entry, exclude=("int8",)) == ("compile", "bf16")
    assert choose(None) == ("torch", None) and choose({"backends": {}}) == ("torch", None)


def test_int8_and_onnx_answer_as_the_fp32_model_on_teacher_frames() -> None:
    path = ROOT / "models" / "follow_line.safetensors"
    frames = teacher_frames("follow_line", 192)
    reference = Model.from_file(path, "fp32").predict(frames[64:])
    with pytest.raises(ValueError, match="calibration frames"):
        build(*load_model(path), "follow_line", "int8")
    for backend in ("onnx", "int8"):
        model = build(*load_model(path), "follow_line", backend, calibration=frames[:64])
        got = model.predict(frames[64:])
        assert model.info()["backend"] == backend and model.info()["network"] == "paper_cnn"
        agreement = (got.probs.argmax(1) == reference.probs.argmax(1)).mean()
        difference = np.abs(got.probs - reference.probs).max()
        if backend == "onnx":  # the same graph in fp32
            assert agreement == 1.0 and difference < 1e-4
        else:  # quantised: near, not equal (the gate holds a trained model to 99.5 % on 5,000 frames)
            assert agreement >= 0.97


def test_the_gate_writes_what_serve_auto_serves(tmp_path: Path) -> None:
    from agent_client.gate import gate

    model = tmp_path / "follow_line.safetensors"
    shutil.copy(ROOT / "models" / "follow_line.safetensors", model)
    result = gate(str(model), task="follow_line", frames=48, rounds=3, backends=["onnx"], progress=False)
    rows = result["backends"]
    assert set(rows) == {"torch:fp32", "onnx:fp32"} and result["cpu"] == cpu_key()
    assert rows["torch:fp32"]["passed"] and rows["onnx:fp32"]["agreement"] >= 0.99 and result["frames"] >= 48
    gates = json.loads((tmp_path / "gates" / "follow_line.json").read_text())
    version = next(iter(gates))
    assert gates[version][cpu_key()]["choice"] == result["choice"] in rows

    # the file says onnx passed and served fastest: auto serves it (where it failed, `choose` keeps torch: above)
    entry = gates[version][cpu_key()]
    entry["backends"]["onnx:fp32"].update(passed=True, frames_per_s=1e9)
    (tmp_path / "gates" / "follow_line.json").write_text(json.dumps(gates))
    child = start_predictor(str(model), extra=["--backend", "auto"])
    try:
        link = PredictorLink(child.address)
        assert link.model_info()["backend"] == "onnx"
        link.close()
    finally:
        stop_process(child.process)
