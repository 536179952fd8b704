"""`prediction-server bench`: model throughput in-process, served throughput and latency, training speed.

All in one run on this machine: an untrained model of `--network` is written to a temporary directory,
measured in-process at batch 1, 8, 16 and 32 in fp32 and bf16, then served by a `prediction-server serve`
subprocess and driven by 1, 4, 16 and 64 concurrent asyncio clients (one process, one connection each,
one frame per request), in the server's default precision (`auto`: bf16 where the CPU runs it natively, else
fp32), which the served figures are compared with. Training speed is measured on random frames for fp32 and
bf16 (batch 64). With the onnx extra, the same model exported to ONNX runs in ONNX Runtime at the same batches.

Then every backend (`backends`) at batch 16 against the machine: the network's FLOPs per frame (convolutions
and matmuls, `torch.utils.flop_counter`), the machine's peak for each precision (a 2048³ matmul: fp32 and
bf16 in torch, int8 by `torch._int_mm`, medians), and each backend's frames/s as a % of its precision's
peak. The fastest is printed; `serve --backend auto` serves it only once `agent-client gate` has passed it
for a trained model (the int8 figure here is calibrated on noise: a speed, not an accuracy).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prediction_server.inference import Model
from prediction_server.modelfile import ModelSpec, save_model
from prediction_server.preprocess import PREPROCESSING, precision_context, resolve_precision
from protocol import AsyncClient, encode_image


def in_process(model: Model, batch: int, seconds: float) -> dict[str, float]:
    """Frames/s and ms per call at one batch size."""
    frames = np.random.default_rng(0).integers(0, 256, (batch, *model.frame_shape), dtype=np.uint8)
    for _ in range(3):
        model.predict(frames)
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        model.predict(frames)
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    return {"frames_per_s": batch / median, "ms_per_call": median * 1000}


async def _drive(port: int, clients: int, seconds: float) -> dict[str, float]:
    conns = [await AsyncClient.connect("127.0.0.1", port, name=f"bench{i}") for i in range(clients)]
    frames = np.random.default_rng(1).integers(0, 256, (clients, 90, 120, 3), dtype=np.uint8)
    latencies: list[float] = []
    done = 0
    stop_at = time.perf_counter() + seconds

    async def agent(i: int) -> None:
        nonlocal done
        image = encode_image(frames[i])
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            await conns[i].request("predict", image=image)
            latencies.append(time.perf_counter() - t0)
            done += 1

    await asyncio.gather(*(agent(i) for i in range(min(clients, 4))))  # warm up a little
    latencies.clear()
    done = 0
    stop_at = time.perf_counter() + seconds
    started = time.perf_counter()
    await asyncio.gather(*(agent(i) for i in range(clients)))
    elapsed = time.perf_counter() - started
    for conn in conns:
        await conn.close()
    lat = np.asarray(latencies) * 1000
    return {
        "frames_per_s": done / elapsed,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
    }


def served(path: Path, clients: list[int], seconds: float) -> dict[int, dict[str, float]]:
    """Throughput and latency through a real server for each client count."""
    proc = subprocess.Popen([sys.executable, "-m", "prediction_server.cli", "serve", "--model", str(path)],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline().rsplit(":", 1)[1])
        return {n: asyncio.run(_drive(port, n, seconds)) for n in clients}
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def training_speed(spec: ModelSpec, precision: str, seconds: float, batch: int = 64) -> float:
    """Training samples/s on random frames."""
    torch.manual_seed(0)
    module = spec.build().to(memory_format=torch.channels_last).train()
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-3)
    preprocess = PREPROCESSING[spec.preprocessing]
    frames = torch.randint(0, 256, (batch, *spec.input_shape, 3), dtype=torch.uint8)
    labels = torch.randint(0, 3, (batch,))
    loss_fn = torch.nn.CrossEntropyLoss()

    def step() -> None:
        x = preprocess(frames).contiguous(memory_format=torch.channels_last)
        with precision_context(precision):
            logits = module(x)
        loss = loss_fn(logits.float(), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def onnx_in_process(path: Path, seconds: float) -> dict[str, Any] | None:
    """The same model exported to ONNX (`prediction-server export`) and run by ONNX Runtime (fp32), at the
    batches `in_process` measures; None without the onnx extra."""
    try:
        from prediction_server.export import onnx_bytes
        from prediction_server.onnxmodel import OnnxBytes, OnnxModel
    except ImportError:
        return None
    try:
        data, _ = onnx_bytes(path)
    except ImportError:  # onnxscript or onnx missing: the export needs them
        return None
    model = OnnxModel(OnnxBytes(path.with_suffix(".onnx"), data, ""))
    out = {}
    for batch in (1, 8, 16, 32):
        out[f"fp32_b{batch}"] = r = in_process(model, batch, seconds)  # type: ignore[arg-type]
        print(f"in-process onnx fp32 batch {batch:2d}: {r['frames_per_s']:7.0f} frames/s "
              f"{r['ms_per_call']:7.2f} ms/call", flush=True)  # fmt: skip
    return out


def flops_per_frame(model: Model) -> float:
    """The FLOPs of one frame's forward pass (convolutions and matmuls, as `torch.utils.flop_counter` counts)."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        model.predict(np.zeros((1, *model.frame_shape), dtype=np.uint8))
    return float(counter.get_total_flops())


def peaks(sizes: tuple[int, ...] = (512, 1024, 2048), repeats: int = 10) -> dict[str, float | None]:
    """The machine's matmul rate, GFLOPS (int8: GOPS), per precision: for each square size, the median of
    `repeats` products; the best size's (None where this torch has no int8 matmul on the CPU). A measured
    rate, not the silicon's: oneDNN's fp32 convolutions can beat MKL's sgemm on some CPUs, so a network may
    run above 100 % of it."""
    out: dict[str, float | None] = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16), ("int8", torch.int8)):
        product = getattr(torch, "_int_mm", None) if dtype == torch.int8 else torch.mm
        rates = []
        for size in sizes:
            a = torch.randint(-128, 128, (size, size), dtype=torch.int8) if dtype == torch.int8 else (
                torch.randn(size, size).to(dtype))  # fmt: skip
            try:
                times = []
                for i in range(repeats + 2):
                    t0 = time.perf_counter()
                    product(a, a)  # type: ignore[misc]
                    if i >= 2:
                        times.append(time.perf_counter() - t0)
            except (RuntimeError, TypeError):
                break
            rates.append(2 * size**3 / statistics.median(times) / 1e9)
        out[name] = max(rates) if rates else None
    return out


def backends_at_16(path: Path, flops: float, seconds: float) -> dict[str, Any]:
    """Every backend at batch 16 (`backends.build` of the model at `path`), its frames/s and % of the peak of
    the precision it computes in; the fastest."""
    from prediction_server.backends import BACKENDS, build
    from prediction_server.modelfile import load_model

    machine = peaks()
    noise = np.random.default_rng(2).integers(0, 256, (64, 90, 120, 3), dtype=np.uint8)
    rows: dict[str, Any] = {}
    for backend in BACKENDS:
        for precision in ("fp32", "bf16") if backend in ("torch", "compile") else ("fp32",):
            module, spec, version = load_model(path)
            try:
                model = build(module, spec, version, path.stem, backend, precision, calibration=noise)
            except (ImportError, ValueError) as exc:  # no onnx extra; bf16 refused where not native
                rows[f"{backend}:{precision}"] = {"error": str(exc)[:200]}
                continue
            rate = in_process(model, 16, seconds)["frames_per_s"]  # type: ignore[arg-type]
            peak = machine.get(model.precision)
            key = f"{backend}:{model.precision}"
            rows[key] = {"frames_per_s": rate, "gflops": rate * flops / 1e9,
                         "percent_of_peak": None if not peak else 100 * rate * flops / 1e9 / peak}  # fmt: skip
            line = f"batch 16, {key:13s} {rate:7.0f} frames/s = {rate * flops / 1e9:6.1f} GFLOPS"
            if peak:
                line += f" = {rows[key]['percent_of_peak']:4.1f}% of the {model.precision} matmul rate ({peak:.0f})"
            print(line, flush=True)
    measured = {k: r for k, r in rows.items() if "frames_per_s" in r}
    fastest = max(measured, key=lambda k: measured[k]["frames_per_s"])
    today = measured[f"torch:{resolve_precision('auto', 'cpu')}"]  # what `serve` runs by default
    speedup = measured[fastest]["frames_per_s"] / today["frames_per_s"]
    print(f"fastest here: {fastest}, {speedup:.2f}x the torch path", flush=True)
    return {"peaks_gflops": machine, "backends": rows, "fastest": fastest, "fastest_vs_torch": speedup}


def scores_at_16(network: str, seconds: float) -> dict[str, float]:
    """What the uncertainty scores cost at batch 16 (the precision `auto` serves): frames/s of `predict` alone on
    the network with 5 heads and dropout 0.3, and each score's frames/s (the same pass keeping its hidden
    layer, then `Model.scores`) as a ratio of it, in one run."""
    spec = ModelSpec(network, {"heads": 5, "dropout": 0.3})
    torch.manual_seed(0)
    model = Model(spec.build().eval(), spec, "bench", "committee")
    frames = np.random.default_rng(0).integers(0, 256, (16, *model.frame_shape), dtype=np.uint8)

    def scored(names: list[str]) -> Callable[[], None]:
        def run() -> None:
            kept = model.predict(frames, keep_hidden=True)
            model.scores(frames, kept.hidden, names, 16)

        return run

    calls = {"predict": lambda: model.predict(frames), "disagreement": scored(["disagreement"]),
             "bald_16_passes": scored(["bald"]), "both": scored(["disagreement", "bald"])}  # fmt: skip
    times: dict[str, list[float]] = {name: [] for name in calls}
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:  # in turns, so that a drifting CPU moves every figure alike
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    rate = {name: 16 / statistics.median(t) for name, t in times.items()}
    out = {"predict_frames_per_s": rate["predict"], **{f"{n}_ratio": rate[n] / rate["predict"] for n in calls}}
    print(f"scores at batch 16 ({model.precision}, 5 heads, dropout 0.3): predict {rate['predict']:.0f} frames/s; "
          + ", ".join(f"{n} {out[f'{n}_ratio']:.2f}x" for n in list(calls)[1:]), flush=True)  # fmt: skip
    return out


def main(args: argparse.Namespace) -> dict[str, Any]:
    """Run everything, print a report, and return the figures."""
    results: dict[str, Any] = {"network": args.network}
    with tempfile.TemporaryDirectory() as tmp:
        spec = ModelSpec(args.network)
        path = Path(tmp) / "bench.safetensors"
        torch.manual_seed(0)
        save_model(path, spec.build(), spec)
        results["in_process"] = {}
        for precision in ("fp32", "bf16"):
            model = Model.from_file(path, precision)
            for batch in (1, 8, 16, 32):
                r = in_process(model, batch, args.seconds / 2)
                results["in_process"][f"{precision}_b{batch}"] = r
                print(f"in-process {precision} batch {batch:2d}: {r['frames_per_s']:7.0f} frames/s "
                      f"{r['ms_per_call']:7.2f} ms/call", flush=True)  # fmt: skip
        results["onnx"] = onnx_in_process(path, args.seconds / 2)
        results["flops_per_frame"] = flops = flops_per_frame(Model.from_file(path, "fp32"))
        print(f"{args.network}: {flops / 1e6:.1f} MFLOP a frame", flush=True)
        results["at_batch_16"] = backends_at_16(path, flops, args.seconds / 2)
        results["scores_at_16"] = scores_at_16(args.network, args.seconds)
        counts = [int(c) for c in args.clients.split(",")]
        results["served"] = served(path, counts, args.seconds)
        for n, r in results["served"].items():
            print(f"served, {n:2d} clients: {r['frames_per_s']:7.0f} frames/s  p50 {r['p50_ms']:6.2f} ms  "
                  f"p99 {r['p99_ms']:6.2f} ms", flush=True)  # fmt: skip
        results["training"] = {p: training_speed(spec, p, args.seconds) for p in ("fp32", "bf16")}
        print(f"training samples/s (batch 64): fp32 {results['training']['fp32']:.0f}, "
              f"bf16 {results['training']['bf16']:.0f}", flush=True)  # fmt: skip
    ip = results["in_process"]
    served_as = results["served_precision"] = resolve_precision("auto", "cpu")  # what `serve` ran in
    if 16 in results["served"]:
        ratio = results["served"][16]["frames_per_s"] / ip[f"{served_as}_b16"]["frames_per_s"]
        results["served16_vs_in_process_b16"] = ratio
        print(f"served at 16 clients / in-process batch 16 ({served_as}) = {ratio:.2f} (goal >= 0.90)")
    if 1 in results["served"]:
        extra = results["served"][1]["p50_ms"] - ip[f"{served_as}_b1"]["ms_per_call"]
        results["served1_p50_minus_in_process_b1_ms"] = extra
        print(f"served p50 at 1 client - in-process batch-1 latency = {extra:.2f} ms (goal <= 0.5 ms)")
    print(f"training bf16 / fp32 = {results['training']['bf16'] / results['training']['fp32']:.2f} (goal >= 2)")
    if results["onnx"]:
        for batch in (1, 16):
            ours = max(ip[f"{p}_b{batch}"]["frames_per_s"] for p in ("fp32", "bf16"))
            ratio = results["onnx"][f"fp32_b{batch}"]["frames_per_s"] / ours
            results[f"onnx_vs_best_torch_b{batch}"] = ratio
            print(f"onnx fp32 / the faster torch precision, batch {batch}: {ratio:.2f}")
    return results
