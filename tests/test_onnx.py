"""ONNX model files (the `onnx` extra): our models exported and checked, a file made outside the project served
and evaluated with the client untouched, hot swaps between ONNX and safetensors under load, hostile files
refused with the old model serving."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from onnx import TensorProto, helper  # noqa: E402

from agent_client.evaluate import evaluate  # noqa: E402
from agent_client.launcher import Stack, start_predictor, stop_process  # noqa: E402
from agent_client.links import PredictorLink  # noqa: E402
from prediction_server.modelfile import ModelFileError  # noqa: E402
from prediction_server.onnxmodel import OnnxModel, read_onnx_bytes  # noqa: E402
from protocol import ProtocolError  # noqa: E402
from simulator_server.env import NavigationEnv  # noqa: E402
from tests.test_agent_e2e import init_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ACTIONS = "turn_left,turn_right,forward"


def teacher_frames(task: str, count: int) -> np.ndarray:
    """The first `count` frames of the teacher's rounds of `task` (seeds from 500,000), in order."""
    env = NavigationEnv(task, label=True)
    frames, seed = [], 500_000
    frame, info = env.reset(seed=seed)
    while len(frames) < count:
        frames.append(frame)
        frame, _, terminated, truncated, info = env.step(info["teacher_action"])
        if terminated or truncated:
            seed += 1
            frame, info = env.reset(seed=seed)
    return np.stack(frames)


@pytest.mark.parametrize("task", ["follow_line", "reach_flag", "reach_correct_object", "eat_disks"])
def test_every_shipped_model_exports_and_answers_as_it_does(task: str, tmp_path: Path) -> None:
    from prediction_server.export import export_model

    out = tmp_path / f"{task}.onnx"
    figures = export_model(ROOT / "models" / f"{task}.safetensors", out, frames=teacher_frames(task, 256))
    assert figures["frames"] == 256 and figures["max_prob_difference"] <= 1e-4 and figures["argmax_differs"] == 0
    served = OnnxModel(read_onnx_bytes(out))
    assert served.info()["network"] == "onnx" and served.spec.world == {"version": 2, **served.spec.world}
    assert served.state_size == (0 if task == "follow_line" else served.state_size) and served.spec.action_names


def test_a_committee_exports_as_its_mean_policy(tmp_path: Path) -> None:
    """A frame network with heads and dropout exports as it acts (the members' mean policy, no dropout), for
    any batch size."""
    from prediction_server.export import export_model
    from prediction_server.modelfile import ModelSpec, save_model

    spec = ModelSpec("small_cnn", {"heads": 3, "dropout": 0.3})
    save_model(tmp_path / "committee.safetensors", spec.build(), spec)
    figures = export_model(tmp_path / "committee.safetensors", tmp_path / "committee.onnx")
    assert figures["max_prob_difference"] <= 1e-4 and figures["argmax_differs"] == 0
    served = OnnxModel(read_onnx_bytes(tmp_path / "committee.onnx"))
    assert served.predict(np.zeros((5, 90, 120, 3), np.uint8)).probs.shape == (5, 3)
    assert "runs as an ONNX graph" in served.score_refusal(["bald"])  # the graph keeps no hidden layer


def tiny(path: Path, *, domain: str = "", frames_shape: tuple = ("n", 90, 120, 3), meta: dict | None = None,
         external: str | None = None) -> Path:  # fmt: skip
    """A small ONNX file made with onnx's own helpers, no code of ours: uint8 frames, their mean colour times a
    3×3 matrix as logits. Its parts can be made hostile: a node's `domain`, the frames' shape, the metadata,
    the matrix's data kept at `external`."""
    channels = frames_shape[-1]  # a well-formed graph whatever the shape: only the contract refuses it
    matrix = np.eye(channels, 3, dtype=np.float32)[[2, 0, 1, *range(3, channels)]]
    weights = helper.make_tensor("w", TensorProto.FLOAT, [channels, 3], matrix.ravel())
    nodes = [helper.make_node("Cast", ["frames"], ["x"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["x", "axes"], ["colour"], keepdims=0),
             helper.make_node("MatMul", ["colour", "w"], ["logits"], domain=domain)]  # fmt: skip
    axes = helper.make_tensor("axes", TensorProto.INT64, [2], [1, 2])
    inputs = [helper.make_tensor_value_info("frames", TensorProto.UINT8, frames_shape)]
    outputs = [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["n", 3])]
    graph = helper.make_graph(nodes, "tiny", inputs, outputs, [weights, axes])
    opsets = [helper.make_opsetid("", 18)] + ([helper.make_opsetid(domain, 1)] if domain else [])
    model = helper.make_model(graph, opset_imports=opsets)
    model.ir_version = 9
    for key, value in (meta if meta is not None else {"activenav.action_names": ACTIONS}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    if external:
        w = model.graph.initializer[0]
        w.ClearField("float_data")
        w.data_location = TensorProto.EXTERNAL
        entry = w.external_data.add()
        entry.key, entry.value = "location", external
    path.write_bytes(model.SerializeToString())
    return path


def test_a_file_made_elsewhere_is_served_evaluated_and_swapped_under_load(tmp_path: Path) -> None:
    onnx_file = tiny(tmp_path / "tiny.onnx")
    init_model(tmp_path / "small.safetensors", network="small_cnn")  # ours, to swap with
    child = start_predictor(str(onnx_file), models_dir=str(tmp_path))
    try:
        with Stack(None) as stack:
            summary = evaluate([stack.simulator], child.address, task="reach_flag", rounds=3, seed=1_000_000,
                               agents=3, time_limit_fraction=0.1, progress=False)  # fmt: skip
        assert summary["rounds"] == 3
        link = PredictorLink(child.address, name="control")
        assert link.model_info()["network"] == "onnx"
        errors: list[BaseException] = []
        answered = [0]
        stop = threading.Event()

        def load() -> None:  # an agent predicting all along
            agent = PredictorLink(child.address, name="agent")
            frames = np.zeros((4, 90, 120, 3), np.uint8)
            try:
                while not stop.is_set():
                    assert len(agent.predict_batch(frames)) == 4
                    answered[0] += 1
            except BaseException as exc:
                errors.append(exc)
            finally:
                agent.close()

        agent = threading.Thread(target=load)
        agent.start()
        for name in ("small.safetensors", "tiny.onnx", "small.safetensors", "tiny.onnx"):
            before = answered[0]
            assert link.load_model(name)["model"]["name"] == Path(name).stem
            while answered[0] == before and not errors:  # at least one batch on each model
                threading.Event().wait(0.01)
        stop.set()
        agent.join(timeout=30)
        link.close()
        assert not errors and answered[0] >= 4
    finally:
        stop_process(child.process)


def test_hostile_onnx_files_are_refused_and_the_old_model_keeps_serving(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    good = tiny(models / "good.onnx")
    (tmp_path / "outside.bin").write_bytes(np.eye(3, dtype=np.float32).tobytes())
    hostile = {
        "custom.onnx": (tiny(models / "custom.onnx", domain="com.evil"), "custom operator domain 'com.evil'"),
        "outside.onnx": (tiny(models / "outside.onnx", external="../outside.bin"), "outside the models directory"),
        "shape.onnx": (tiny(models / "shape.onnx", frames_shape=("n", 90, 120, 4)), "(N, H, W, 3)"),
        "actions.onnx": (tiny(models / "actions.onnx", meta={}), "activenav.action_names"),
        "junk.onnx": (models / "junk.onnx", "not an ONNX file"),
        "fifo.onnx": (models / "fifo.onnx", "not a regular file"),
    }
    (models / "junk.onnx").write_bytes(b"\x08\x01garbage" * 10)
    os.mkfifo(models / "fifo.onnx")
    with pytest.raises(ModelFileError, match="more than the 100 allowed"):
        read_onnx_bytes(good, max_bytes=100)
    child = start_predictor(str(good), models_dir=str(models))
    try:
        link = PredictorLink(child.address, name="control")
        for name, (_, says) in hostile.items():
            with pytest.raises(ProtocolError, match="still serving good") as caught:
                link.load_model(name)
            assert says in str(caught.value) and name in str(caught.value), name
        assert link.model_info()["name"] == "good" and len(link.predict_batch(np.zeros((1, 90, 120, 3), np.uint8)))
        link.close()
    finally:
        stop_process(child.process)


def test_the_export_command(tmp_path: Path) -> None:
    out = tmp_path / "fl.onnx"
    done = subprocess.run([sys.executable, "-m", "prediction_server.cli", "export", str(ROOT / "models" /
                           "follow_line.safetensors"), "--out", str(out)], capture_output=True, text=True,
                          timeout=200)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["argmax_differs"] == 0 and out.stat().st_size == summary["bytes"]


def test_a_torch_sequential_exported_as_the_docs_say_is_served(tmp_path: Path) -> None:
    import torch

    policy = torch.nn.Sequential(torch.nn.AvgPool2d(10), torch.nn.Flatten(), torch.nn.Linear(3 * 9 * 12, 3))
    path = tmp_path / "policy.onnx"
    torch.onnx.export(policy, (torch.zeros(1, 3, 90, 120),), str(path), input_names=["frames"],
                      output_names=["logits"], dynamic_shapes={"input": {0: torch.export.Dim("batch")}})  # fmt: skip
    model = onnx.load(str(path))
    for key, value in {"activenav.action_names": ACTIONS, "activenav.preprocessing": "rgb"}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    served = OnnxModel(read_onnx_bytes(path))
    frames = np.random.default_rng(0).integers(0, 256, (5, 90, 120, 3), dtype=np.uint8)
    got = served.predict(frames)
    with torch.no_grad():
        want = torch.softmax(policy(torch.as_tensor(frames).permute(0, 3, 1, 2).float() / 255), 1).numpy()
    np.testing.assert_allclose(got.probs, want, atol=1e-5)
