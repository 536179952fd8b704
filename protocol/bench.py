"""Round trips of a 90x120x3 frame through `protocol`, against a bare-socket echo baseline.

    python -m protocol.bench [--seconds 3] [--shape 90,120,3]

Both servers run as separate processes on loopback; the client sends one frame, waits for the echo, and
repeats. The baseline does only what any length-prefixed TCP echo must do (read the length, read the body,
write it back), with no msgpack, no envelope and no validation.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np

from protocol.cli import add_json_flag, emit
from protocol.client import Client
from protocol.codec import decode_image, encode_image
from protocol.framing import DEFAULT_MAX_MESSAGE, HEADER
from protocol.server import Server, Session


class EchoServer(Server):
    """A server whose `echo` op validates an image and sends it back: the protocol half of the bench."""

    kind = "echo"

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.register("echo", self._echo)

    def _echo(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        image = decode_image(request.get("image"))
        return {"image": encode_image(image)}


def _serve_bare() -> None:
    listener = socket.create_server(("127.0.0.1", 0))
    print(f"listening on 127.0.0.1:{listener.getsockname()[1]}", flush=True)
    conn, _ = listener.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = bytearray(DEFAULT_MAX_MESSAGE)
    view = memoryview(buf)
    while True:
        got = 0
        while got < HEADER.size:
            k = conn.recv_into(view[got : HEADER.size])
            if k == 0:
                return
            got += k
        (n,) = HEADER.unpack_from(buf)
        got = 0
        while got < n:
            got += conn.recv_into(view[HEADER.size + got : HEADER.size + n])
        conn.sendall(view[: HEADER.size + n])


def _start(kind: str) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "protocol.bench", "--serve", kind], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    return proc, int(line.rsplit(":", 1)[1])


def _time_loop(step: Any, seconds: float) -> list[float]:
    """Per-round-trip times in seconds, collected in batches of 200 for a stable median."""
    samples: list[float] = []
    deadline = time.perf_counter() + seconds
    for _ in range(200):  # warm up
        step()
    while time.perf_counter() < deadline:
        t0 = time.perf_counter()
        for _ in range(200):
            step()
        samples.append((time.perf_counter() - t0) / 200)
    return samples


def run_bench(seconds: float, shape: tuple[int, ...]) -> dict[str, Any]:
    """Measure both and return the figures."""
    frame = np.random.default_rng(0).integers(0, 256, size=shape, dtype=np.uint8)
    results: dict[str, Any] = {"shape": list(shape), "frame_bytes": frame.nbytes}

    proc, port = _start("bare")
    try:
        sock = socket.create_connection(("127.0.0.1", port))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        payload = HEADER.pack(frame.nbytes) + frame.tobytes()
        buf = bytearray(len(payload))
        view = memoryview(buf)

        def bare_step() -> None:
            sock.sendall(payload)
            got = 0
            while got < len(buf):
                got += sock.recv_into(view[got:])

        bare = _time_loop(bare_step, seconds)
        sock.close()
    finally:
        proc.wait(timeout=10)

    proc, port = _start("protocol")
    try:
        with Client("127.0.0.1", port, name="bench") as client:
            encoded = encode_image(frame)

            def protocol_step() -> None:
                reply = client.request("echo", image=encoded)
                decode_image(reply["image"], shape=shape)

            proto = _time_loop(protocol_step, seconds)
    finally:
        proc.terminate()
        proc.wait(timeout=10)

    for name, samples in (("bare_socket", bare), ("protocol", proto)):
        median = statistics.median(samples)
        results[name] = {"us_per_round_trip": round(median * 1e6, 1), "round_trips_per_s": round(1 / median)}
    results["protocol_rate_vs_bare"] = round(statistics.median(bare) / statistics.median(proto), 3)
    return results


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(prog="python -m protocol.bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--shape", default="90,120,3", help="frame shape, comma separated")
    parser.add_argument("--serve", choices=["bare", "protocol"], help=argparse.SUPPRESS)
    add_json_flag(parser)
    args = parser.parse_args(argv)
    if args.serve == "bare":
        _serve_bare()
        return
    if args.serve == "protocol":
        EchoServer().run("127.0.0.1", 0)
        return
    shape = tuple(int(d) for d in args.shape.split(","))
    results = run_bench(args.seconds, shape)
    print(f"frame {shape} ({results['frame_bytes']} bytes), request + reply each carry the frame")
    for name in ("bare_socket", "protocol"):
        r = results[name]
        print(f"  {name:12s} {r['us_per_round_trip']:8.1f} us/round trip  {r['round_trips_per_s']:7d} round trips/s")
    print(f"  protocol rate / bare-socket rate = {results['protocol_rate_vs_bare']:.2f} (goal >= 0.50)")
    emit(results, args.json)


if __name__ == "__main__":
    main()
