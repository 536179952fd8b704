"""`examples/bc_reach_flag.py`, small: imitation's behaviour cloning from our teacher, the policy exported to
ONNX, served and evaluated by the client as it is. Skipped without imitation and Stable-Baselines3 (CI installs
them: imitation pins an old gymnasium, so it goes in with --no-deps, as the example says)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("imitation")
pytest.importorskip("stable_baselines3")
pytest.importorskip("onnxruntime")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "bc_reach_flag.py"


def load_example() -> object:
    spec = importlib.util.spec_from_file_location("bc_reach_flag", EXAMPLE)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_exported_policy_chooses_what_the_sb3_policy_chooses(tmp_path: Path) -> None:
    from prediction_server.onnxmodel import OnnxModel, read_onnx_bytes

    example = load_example()
    venv = example.make_venv(1, 0)
    policy = example.ActorCriticCnnPolicy(venv.observation_space, venv.action_space, lambda _: 1e-3)
    example.export_onnx(policy, str(tmp_path / "p.onnx"))
    served = OnnxModel(read_onnx_bytes(tmp_path / "p.onnx"))
    frames = np.random.default_rng(0).integers(0, 256, (8, 90, 120, 3), dtype=np.uint8)
    theirs, _ = policy.predict(np.transpose(frames, (0, 3, 1, 2)), deterministic=True)
    names = ("forward", "backward", "turn_left", "turn_right")
    assert served.predict(frames).actions == [names[int(a)] for a in theirs]


def test_the_example_runs_small_end_to_end(tmp_path: Path) -> None:
    small = ["--rounds", "4", "--epochs", "1", "--eval-rounds", "2", "--onnx", str(tmp_path / "bc.onnx")]
    done = subprocess.run([sys.executable, str(EXAMPLE), *small], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "served and evaluated by agent-client" in done.stdout and (tmp_path / "bc.onnx.rounds.jsonl").exists()
