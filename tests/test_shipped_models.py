"""Every shipped model file loads unchanged and computes what it computed when it shipped: its probabilities on
the first 40 teacher frames of a round of its task (fp32, the teacher's actions as the actions taken), against
`shipped_probs.json`, which the networks wrote before they were composed of parts (the same to 6 decimals on the
machine that wrote it; 1e-4 here leaves room for another CPU's fp32 kernels)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from prediction_server.inference import Model
from simulator_server.config import ACTIONS
from simulator_server.env import NavigationEnv

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = json.loads((Path(__file__).parent / "shipped_probs.json").read_text())


def played(task: str, frames: int = 40) -> np.ndarray:
    """The model's probabilities, frame by frame, on the teacher's round of seed 1,000,003."""
    torch.set_num_threads(1)
    model = Model.from_file(ROOT / "models" / f"{task}.safetensors", "fp32")
    env = NavigationEnv(task, label=True)
    frame, info = env.reset(seed=1_000_003)
    state, probs = None, []
    for _ in range(frames):
        action = info["teacher_action"]
        p = model.predict(frame[None], state)
        # where the state carries the action taken, it is the teacher's (teacher-forced: no argmax ties fed back)
        state = None if p.state is None else model.with_taken(p.state, [ACTIONS[action]])
        probs.append(p.probs[0])
        frame, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return np.array(probs)


@pytest.mark.parametrize("task", sorted(GOLDEN))
def test_a_shipped_model_computes_what_it_shipped_with(task: str) -> None:
    golden = np.array(GOLDEN[task])
    mine = played(task, len(golden))
    assert mine.shape == golden.shape
    np.testing.assert_allclose(mine, golden, rtol=0, atol=1e-4)
    top = np.sort(golden, axis=1)
    clear = top[:, -1] - top[:, -2] > 1e-3  # where two actions tie, another CPU may pick the other
    assert (mine.argmax(1) == golden.argmax(1))[clear].all()
