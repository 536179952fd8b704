"""`agent-client bench`: end-to-end evaluation frames/s against the CNN alone, in one run, and where a tick goes.

Starts the simulator and prediction servers locally on a model (the task's shipped one by default; the
predictor on `--backend`, default `auto`: what the model's gate chose for this CPU, else torch), then:

- **ours**: `evaluate` with K lock-step agents, the network only (every frame needs a prediction), R rounds:
  network frames/s of the whole loop (resets, encoding, both servers, the client), and the same with the
  teacher's rounds on the same seeds (what `agent-client evaluate` runs by default; those figures count the
  teacher's frames too);
- **where a tick goes**, from the client's clock: `predict_batch` (split into the CNN's compute, from the
  predictor's own `stats`, and the rest: protocol, queue, thread hand-offs), `step_many` and `reset_many` (the
  simulator, both ways over TCP), and the agent's own work (the remainder);
- **baseline**: the same model file in-process on the backend the predictor serves (batch K, random frames),
  measured in a separate process (the agent never imports torch) while nothing else runs.

It prints both and their ratio.
"""

from __future__ import annotations

import collections
import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from typing import Any

from agent_client.evaluate import evaluate
from agent_client.launcher import Stack
from agent_client.links import PredictorLink, SimVecLink
from agent_client.seeds import DEMO

_BASELINE = """
import json, sys, time
import numpy as np
from prediction_server.backends import build
from prediction_server.modelfile import load_model
batch, seconds, backend, precision = int(sys.argv[2]), float(sys.argv[3]), sys.argv[4], sys.argv[5]
model = build(*load_model(sys.argv[1]), "bench", backend, precision)
frames = np.random.default_rng(0).integers(0, 256, (batch, *model.frame_shape), dtype=np.uint8)
for _ in range(3):
    model.predict(frames)
times, end = [], time.perf_counter() + seconds
while time.perf_counter() < end:
    t0 = time.perf_counter(); model.predict(frames); times.append(time.perf_counter() - t0)
times.sort()
print(json.dumps({"frames_per_s": batch / times[len(times) // 2], "calls": len(times), "precision": model.precision,
                  "backend": model.backend}))
"""
TIMED = {PredictorLink: ("predict_batch",), SimVecLink: ("step_many", "reset_many")}


def cnn_rate(model: str, batch: int, seconds: float, backend: str = "torch", precision: str = "auto") -> dict:
    """The model's in-process frames/s at `batch` (median call) on `backend` in `precision`, measured in a
    fresh process."""
    argv = [sys.executable, "-c", _BASELINE, model, str(batch), str(seconds), backend, precision]
    out = subprocess.run(argv, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@contextlib.contextmanager
def timed() -> Iterator[dict[str, float]]:
    """Seconds spent in each of the links' calls of `TIMED`, by name, while the block runs."""
    spent: dict[str, float] = collections.defaultdict(float)
    originals = {(cls, name): getattr(cls, name) for cls, names in TIMED.items() for name in names}

    def clocked(name: str, method: Any) -> Any:
        def call(self: Any, *args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return method(self, *args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - t0

        return call

    for (cls, name), method in originals.items():
        setattr(cls, name, clocked(name, method))
    try:
        yield spent
    finally:
        for (cls, name), method in originals.items():
            setattr(cls, name, method)


def bench(*, task: str, model: str, agents: int, rounds: int, seconds: float, backend: str = "auto",
          progress: bool = False) -> dict[str, Any]:  # fmt: skip
    """Measure; the figures."""
    with Stack(model, predictor_args=["--backend", backend]) as stack:
        link = PredictorLink(stack.predictor, name="bench")
        served = link.model_info()
        # warm-up: textures, the first batches
        evaluate([stack.simulator], link, task=task, rounds=agents, seed=DEMO.start, agents=agents,
                 teacher_rounds=False, progress=False)  # fmt: skip
        before = link.client.request("stats")
        with timed() as spent:
            started = time.perf_counter()
            net = evaluate([stack.simulator], link, task=task, rounds=rounds, seed=DEMO.start + 1000,
                           agents=agents, teacher_rounds=False, progress=progress)  # fmt: skip
            net_s = time.perf_counter() - started
        after = link.client.request("stats")
        both = evaluate([stack.simulator], link, task=task, rounds=rounds, seed=DEMO.start + 1000,
                        agents=agents, progress=progress)  # fmt: skip
        link.close()
    # the CNN's share of predict_batch: the predictor's batches during the run times their median compute
    batches = after["batches"] - before["batches"]
    compute = batches * after["compute_ms"]["p50"] / 1000
    ticks = {"cnn": compute, "predict_protocol": spent["predict_batch"] - compute, "step_many": spent["step_many"],
             "reset_many": spent["reset_many"]}  # fmt: skip
    ticks["agent"] = net_s - sum(spent.values())
    baseline = cnn_rate(model, agents, seconds, served["backend"], served["precision"])
    ratio = net["frames_per_s"] / baseline["frames_per_s"]
    return {
        "task": task,
        "model": model,
        "agents": agents,
        "rounds": rounds,
        "backend": f"{served['backend']}:{served['precision']}",
        "evaluation_frames_per_s": round(net["frames_per_s"], 1),
        "evaluation_seconds": round(net_s, 1),
        "evaluation_with_teacher_frames_per_s": round(both["frames_per_s"], 1),
        "cnn_in_process_frames_per_s": round(baseline["frames_per_s"], 1),
        "cnn_precision": baseline["precision"],
        "ratio": round(ratio, 2),
        "ticks": batches,
        "tick_ms": {k: round(v / max(batches, 1) * 1000, 3) for k, v in ticks.items()},
        "tick_share": {k: round(v / net_s, 3) for k, v in ticks.items()},
    }
