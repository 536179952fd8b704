"""`agent-client soak`: N agents for M minutes against one simulator and one predictor, watching for leaks.

Starts both servers locally (or uses `--sim`/`--predictor`), then each agent, in its own thread with its own
two connections, plays rounds one after another with the network driving (a `step` and a `predict` per frame,
as a single-environment agent does), seeds from the demo range. Every `sample_s` seconds the servers' resident
memory (from /proc, local servers only) is sampled. At the end: rounds, frames, errors, step and predict
latency percentiles (each a whole round trip), and each server's RSS range and trend (the mean of the last
quarter of the samples minus that of the first quarter).
"""

from __future__ import annotations

import statistics
import threading
import time
from contextlib import ExitStack
from typing import Any

from tqdm import tqdm

from agent_client.launcher import Stack
from agent_client.links import PredictorLink, SimLink
from agent_client.seeds import DEMO


def rss_mb(pid: int) -> float | None:
    """Resident memory of process `pid` in MB (/proc), None when it cannot be read."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS")) / 1024
    except (OSError, StopIteration):
        return None


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    ordered = sorted(values)
    return {"p50": round(statistics.median(ordered), 3), "p99": round(ordered[int(0.99 * (len(ordered) - 1))], 3)}


def _memory(samples: list[float]) -> dict[str, float | None]:
    if not samples:
        return {"min_mb": None, "max_mb": None, "trend_mb": None}
    quarter = max(1, len(samples) // 4)
    trend = statistics.mean(samples[-quarter:]) - statistics.mean(samples[:quarter])
    return {"min_mb": round(min(samples), 1), "max_mb": round(max(samples), 1), "trend_mb": round(trend, 1)}


def soak(*, task: str, model: str | None, agents: int, minutes: float, sim: str | None = None,
         predictor: str | None = None, sample_s: float = 5.0, progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Run the soak; its figures."""
    stop = threading.Event()
    lock = threading.Lock()
    counts = {"rounds": 0, "frames": 0, "errors": 0}
    step_ms: list[float] = []
    predict_ms: list[float] = []
    errors: list[str] = []

    def agent(i: int, sim_address: str, pred_address: str) -> None:
        block = 500_000 // max(agents, 1)  # the demo range's second half, shared out among the agents
        rounds = 0
        while not stop.is_set():
            try:
                link, pred = SimLink(sim_address, name=f"soak{i}"), PredictorLink(pred_address, name=f"soak{i}")
                try:
                    while not stop.is_set():
                        frame, _ = link.reset(task, DEMO.seed(500_000 + i * block + rounds % block))
                        done, frames, steps, predicts = False, 0, [], []
                        while not done and not stop.is_set():
                            t0 = time.perf_counter()
                            action = pred.predict(frame)["action"]
                            t1 = time.perf_counter()
                            frame, _, terminated, truncated, _ = link.step(action)
                            steps.append((time.perf_counter() - t1) * 1000)
                            predicts.append((t1 - t0) * 1000)
                            frames += 1
                            done = terminated or truncated
                        rounds += 1
                        with lock:
                            counts["rounds"] += done
                            counts["frames"] += frames
                            step_ms.extend(steps)
                            predict_ms.extend(predicts)
                finally:
                    link.close()
                    pred.close()
            except Exception as exc:  # counted and reported; the agent reconnects
                with lock:
                    counts["errors"] += 1
                    errors.append(f"agent {i}: {type(exc).__name__}: {exc}")
                time.sleep(0.5)

    with ExitStack() as stack:
        pids: dict[str, int] = {}
        if not sim or not predictor:
            local = stack.enter_context(Stack(None if predictor else model))
            sim, predictor = sim or local.simulator, predictor or local.predictor
            pids = {child.name: child.process.pid for child in local.children}
        memory: dict[str, list[float]] = {name: [] for name in pids}
        threads = [threading.Thread(target=agent, args=(i, sim, predictor), daemon=True) for i in range(agents)]
        started = time.perf_counter()
        for t in threads:
            t.start()
        end = started + minutes * 60
        bar = tqdm(total=int(minutes * 60), desc="soak", unit="s", disable=not progress)
        while time.perf_counter() < end:
            time.sleep(min(sample_s, max(end - time.perf_counter(), 0)))
            for name, pid in pids.items():
                rss = rss_mb(pid)
                if rss is not None:
                    memory[name].append(rss)
            bar.n = int(time.perf_counter() - started)
            bar.set_postfix(rounds=counts["rounds"], errors=counts["errors"])
            bar.refresh()
        stop.set()
        for t in threads:
            t.join(timeout=30)
        bar.close()
        elapsed = time.perf_counter() - started
    return {
        "task": task,
        "agents": agents,
        "seconds": round(elapsed, 1),
        **counts,
        "frames_per_s": round(counts["frames"] / elapsed, 1),
        "step_ms": _percentiles(step_ms),
        "predict_ms": _percentiles(predict_ms),
        "memory": {name: _memory(samples) for name, samples in memory.items()},
        "first_errors": errors[:5],
    }
