"""`agent-client bench`: end-to-end evaluation frames/s against the CNN alone, in one run.

Starts the simulator and prediction servers locally on a model (the task's shipped one by default), then:

- **ours**: `evaluate` with K lock-step agents, the network only (every frame needs a prediction), R rounds:
  simulator frames/s of the whole loop (resets, encoding, both servers, the client), and the same with the
  teacher's rounds on the same seeds (what `agent-client evaluate` runs by default);
- **baseline**: the same model file in-process (`prediction_server.inference.Model` in the precision the
  server runs by default: bf16 where the CPU has it natively, else fp32; batch K, random frames), measured in
  a separate process (the agent never imports torch) while nothing else runs.

It prints both and their ratio (issue goal: evaluation ≥ 60 % of the CNN's batch-K rate).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import Any

from agent_client.evaluate import evaluate
from agent_client.launcher import Stack
from agent_client.seeds import DEMO

_BASELINE = """
import json, sys, time
import numpy as np
from prediction_server.inference import Model
model = Model.from_file(sys.argv[1], "auto")
batch, seconds = int(sys.argv[2]), float(sys.argv[3])
frames = np.random.default_rng(0).integers(0, 256, (batch, *model.frame_shape), dtype=np.uint8)
for _ in range(3):
    model.predict(frames)
times, end = [], time.perf_counter() + seconds
while time.perf_counter() < end:
    t0 = time.perf_counter(); model.predict(frames); times.append(time.perf_counter() - t0)
times.sort()
print(json.dumps({"frames_per_s": batch / times[len(times) // 2], "calls": len(times), "precision": model.precision}))
"""


def cnn_rate(model: str, batch: int, seconds: float) -> dict[str, Any]:
    """The model's in-process frames/s at `batch` (median call) and its `precision` (the default's, as the
    server runs it), measured in a fresh process."""
    out = subprocess.run([sys.executable, "-c", _BASELINE, model, str(batch), str(seconds)], capture_output=True,
                         text=True, check=True).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


def bench(*, task: str, model: str, agents: int, rounds: int, seconds: float, progress: bool = False) -> dict[str, Any]:
    """Measure; the figures."""
    baseline = cnn_rate(model, agents, seconds)
    with Stack(model) as stack:
        # warm-up: textures, the first batches
        evaluate([stack.simulator], stack.predictor, task=task, rounds=agents, seed=DEMO.start, agents=agents,
                 teacher_rounds=False, progress=False)  # fmt: skip
        started = time.perf_counter()
        net = evaluate([stack.simulator], stack.predictor, task=task, rounds=rounds, seed=DEMO.start + 1000,
                       agents=agents, teacher_rounds=False, progress=progress)  # fmt: skip
        net_s = time.perf_counter() - started
        both = evaluate([stack.simulator], stack.predictor, task=task, rounds=rounds, seed=DEMO.start + 1000,
                        agents=agents, progress=progress)  # fmt: skip
    ratio = net["frames_per_s"] / baseline["frames_per_s"]
    return {
        "task": task,
        "model": model,
        "agents": agents,
        "rounds": rounds,
        "evaluation_frames_per_s": round(net["frames_per_s"], 1),
        "evaluation_seconds": round(net_s, 1),
        "evaluation_with_teacher_frames_per_s": round(both["frames_per_s"], 1),
        "cnn_in_process_frames_per_s": round(baseline["frames_per_s"], 1),
        "cnn_precision": baseline["precision"],
        "ratio": round(ratio, 2),
        "goal": 0.6,
    }
