"""`simulator-server bench --fairness`: does one greedy connection hold everyone else up?

Starts `simulator-server serve` (one process), then measures a bystander session that steps one request at a
time (send, wait for the reply, send the next), first alone and then while an attacker connection pipelines
work in one write and reads its replies as they come:

- `resets`: 300 `reset`s (each a few milliseconds of world generation),
- `steps`: 20,000 `step`s,
- `vectors`: 30 `reset_many` of 64 environments (the heaviest single message a client may send).

The attacker sends burst after burst until the bystander has taken 200 steps. For each attack it reports
the bystander's p50 and p99 latency over those 200 steps (median over rounds), the ratio to its unloaded
p99, and whether it met the goal: p99 at most max(3 × unloaded p99, 50 ms). Latencies are whole round trips
on loopback (encode, send, serve, decode).
"""

from __future__ import annotations

import socket
import statistics
import struct
import threading
import time
from typing import Any

import msgpack

from protocol import PROTOCOL_VERSION, Client
from protocol.framing import SocketReader
from simulator_server.bench import served

ATTACKS = {
    "resets": lambda i: {"id": i, "op": "reset", "task": "reach_correct_object", "seed": i},
    "steps": lambda i: {"id": i, "op": "step", "action": "turn_left"},
    "vectors": lambda i: {"id": i, "op": "reset_many", "task": "eat_disks", "seeds": list(range(i * 64, i * 64 + 64))},
}
COUNTS = {"resets": 300, "steps": 20_000, "vectors": 30}


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def _bystander(address: tuple[str, int], steps: int) -> list[float]:
    """Step latencies (ms) of a one-request-at-a-time session, `steps` of them."""
    with Client(*address, name="bystander") as client:
        client.request("reset", task="reach_flag", seed=1)
        times: list[float] = []
        while len(times) < steps:
            t0 = time.perf_counter()
            reply = client.request("step", action="turn_left")
            times.append((time.perf_counter() - t0) * 1000)
            if reply["terminated"] or reply["truncated"]:
                client.request("reset", task="reach_flag", seed=len(times))
        return times


def _frame(message: dict[str, Any]) -> bytes:
    body = msgpack.packb(message)
    return struct.pack(">I", len(body)) + body


def _attack(address: tuple[str, int], kind: str, started: threading.Event, enough: threading.Event) -> int:
    """Pipeline bursts of COUNTS[kind] requests, each in one write, reading the replies as they come, until the
    bystander has `enough`; the requests sent."""
    sock = socket.create_connection(address, timeout=120)
    reader = SocketReader(sock, 64 * 2**20)
    sock.sendall(_frame({"id": 0, "op": "hello", "protocol": PROTOCOL_VERSION, "client": "attacker"}))
    reader.read()
    if kind == "steps":
        sock.sendall(_frame({"id": 0, "op": "reset", "task": "reach_flag", "seed": 2}))
        reader.read()
    sent = 0
    while not enough.is_set():
        burst = b"".join(_frame(ATTACKS[kind](sent + i + 1)) for i in range(COUNTS[kind]))
        writer = threading.Thread(target=sock.sendall, args=(burst,), daemon=True)  # the server pushes back
        writer.start()
        started.set()
        for _ in range(COUNTS[kind]):
            reader.read()
        writer.join()
        sent += COUNTS[kind]
    sock.close()
    return sent


def measure(address: tuple[str, int], kind: str, steps: int = 200) -> dict[str, Any]:
    """The bystander's step latencies over `steps` steps while `kind` bursts are being served."""
    started, enough = threading.Event(), threading.Event()
    sent: list[int] = []
    attacker = threading.Thread(target=lambda: sent.append(_attack(address, kind, started, enough)), daemon=True)
    attacker.start()
    started.wait()
    time.sleep(0.05)  # the burst is in the server's queue
    try:
        times = _bystander(address, steps)
    finally:
        enough.set()
        attacker.join()
    return {"attack": kind, "sent": sent[0] if sent else 0, "p50_ms": statistics.median(times),
            "p99_ms": _percentile(times, 0.99)}  # fmt: skip


def main(rounds: int = 3) -> dict[str, Any]:
    """Serve, measure unloaded, then each attack `rounds` times; the medians over rounds."""
    with served() as address:
        _bystander(address, 100)  # warm up (textures, caches)
        alone = _bystander(address, 400)
        base_p99 = _percentile(alone, 0.99)
        goal = max(3 * base_p99, 50.0)
        results = []
        for kind in ATTACKS:
            runs = [measure(address, kind) for _ in range(rounds)]
            p99 = statistics.median(r["p99_ms"] for r in runs)
            p50 = statistics.median(r["p50_ms"] for r in runs)
            sent = statistics.median(r["sent"] for r in runs)
            results.append({"attack": kind, "burst": COUNTS[kind], "sent_median": sent,
                            "p50_ms": round(p50, 2), "p99_ms": round(p99, 2), "p99_ratio": round(p99 / base_p99, 1),
                            "goal_ms": round(goal, 1), "meets_goal": p99 <= goal})  # fmt: skip
    return {"unloaded": {"p50_ms": round(statistics.median(alone), 2), "p99_ms": round(base_p99, 2)},
            "attacks": results, "rounds": rounds}  # fmt: skip
