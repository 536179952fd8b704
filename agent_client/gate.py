"""`agent-client gate`: which backend may serve a model on this machine, measured as a user would.

For the model file and its task, on servers it starts here:

1. teacher frames: `--frames` held out (the test seed range) and 256 for calibration (the training range);
2. for the reference (`torch` in fp32) and each candidate backend (`prediction-server serve --backend B`):
   - the argmax on every held-out frame, a recurrent model's memory carried through each round;
   - `--rounds` evaluation rounds, the network alone, on the same seeds for every backend;
   - served frames/s: one connection sending `predict_batch` of 16 held-out frames, median of 0.1 s windows,
     measured once all the backends are up, in turns (three rounds of them), so that the speeds compared come
     from the same minutes of a machine whose speed drifts;
3. a candidate passes when its argmax agrees with the reference's on at least 99.5 % of the frames and its
   success rate lies inside the reference's 95 % interval (Wilson); the reference passes by definition.

The results go to `MODELS_DIR/gates/NAME.json` under the model's version and the predictor's CPU
(`model_info`'s `cpu`), where `prediction-server serve --backend auto` reads them: it serves the fastest
backend that passed.
"""

from __future__ import annotations

import datetime
import os
import statistics
import tempfile
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from agent_client.collect import collect
from agent_client.evaluate import evaluate, load_records
from agent_client.launcher import LaunchError, start_predictor, start_simulator, stop_process
from agent_client.links import PredictorLink
from agent_client.seeds import EVAL, TEST, TRAIN
from agent_client.stats import mcnemar_p, wilson_interval
from protocol.dataset import load_dataset
from protocol.gates import choose, write_entry

CANDIDATES = ("torch", "compile", "onnx", "int8")
REFERENCE = "torch:fp32"
MIN_AGREEMENT = 0.995
CALIBRATION_FRAMES = 256


def episodes_of(dataset: str) -> list[np.ndarray]:
    """The frames of each round of a data set, in order."""
    samples, _ = load_dataset(dataset)
    rounds = []
    for episode in np.unique(samples.episode):
        rows = np.flatnonzero(samples.episode == episode)
        rounds.append(samples.frames[rows[np.argsort(samples.step[rows], kind="stable")]])
    return rounds


def argmaxes(link: PredictorLink, rounds: Sequence[np.ndarray]) -> np.ndarray:
    """The model's argmax on every frame of `rounds` (concatenated in order), each round played from its first
    frame with the model's memory carried, the rounds side by side in batches."""
    out = [np.zeros(len(r), dtype=np.int64) for r in rounds]
    memory: list[Any] = [None] * len(rounds)
    names = link.model_info()["action_names"]
    for t in range(max(len(r) for r in rounds)):
        live = [i for i, r in enumerate(rounds) if t < len(r)]
        results = link.predict_batch(np.stack([rounds[i][t] for i in live]), memory=[memory[i] for i in live])
        for i, result in zip(live, results, strict=True):
            out[i][t] = names.index(result["action"])
            memory[i] = result.get("memory")
    return np.concatenate(out)


def served_rate(link: PredictorLink, frames: np.ndarray, seconds: float = 2.0, batch: int = 16) -> float:
    """Frames/s of `predict_batch` of `batch` frames on one connection: the median of 0.1 s windows."""
    frames = frames[:batch]
    for _ in range(3):
        link.predict_batch(frames)
    rates, end = [], time.perf_counter() + seconds
    while time.perf_counter() < end:
        t0, n = time.perf_counter(), 0
        while time.perf_counter() - t0 < 0.1:
            link.predict_batch(frames)
            n += len(frames)
        rates.append(n / (time.perf_counter() - t0))
    return statistics.median(rates)


def measure(model: str, backend: str, precision: str, sim: str, *, task: str, rounds: list[np.ndarray],
            calibration: str, eval_rounds: int, workdir: str) -> tuple[dict[str, Any], Any]:  # fmt: skip
    """One backend's answers (see the module docstring), and its predictor, left running for the speed turns
    (None, and `error` in the figures, where it would not start)."""
    extra = ["--backend", backend, "--precision", precision, "--calibration", calibration]
    try:
        child = start_predictor(model, extra=extra)
    except LaunchError as exc:
        return {"error": str(exc).strip().splitlines()[-1][:300], "passed": False}, None
    try:
        link = PredictorLink(child.address, name="gate")
        info = link.model_info()
        figures: dict[str, Any] = {"backend": info["backend"], "precision": info["precision"], "cpu": info["cpu"],
                                   "version": info["version"]}  # fmt: skip
        figures["argmax"] = argmaxes(link, rounds)
        out = os.path.join(workdir, f"{backend}-{precision}.jsonl")
        evaluate([sim], link, task=task, rounds=eval_rounds, seed=EVAL.start, teacher_rounds=False, out=out,
                 progress=False)  # fmt: skip
        figures["successes"] = [r.success for r in sorted(load_records(out), key=lambda r: r.round)]
        link.close()
        return figures, child
    except BaseException:
        stop_process(child.process)
        raise


def speeds(children: dict[str, Any], frames: np.ndarray, turns: int = 3, seconds: float = 1.0) -> dict[str, float]:
    """Each running predictor's served frames/s (`served_rate`), measured in `turns` turns; the medians."""
    links = {k: PredictorLink(child.address, name="gate-speed") for k, child in children.items()}
    try:
        rates: dict[str, list[float]] = {k: [] for k in links}
        for _ in range(turns):
            for key, link in links.items():
                rates[key].append(served_rate(link, frames, seconds))
        return {k: statistics.median(v) for k, v in rates.items()}
    finally:
        for link in links.values():
            link.close()


def judge(reference: dict[str, Any], candidate: dict[str, Any]) -> dict[str, Any]:
    """A candidate's row of the gate against the reference's figures."""
    if "error" in candidate:
        return candidate
    agreement = float((candidate["argmax"] == reference["argmax"]).mean())
    ours, theirs = np.asarray(candidate["successes"]), np.asarray(reference["successes"])
    low, high = wilson_interval(int(theirs.sum()), len(theirs))
    success = float(ours.mean())
    won, lost = int((ours & ~theirs).sum()), int((~ours & theirs).sum())
    return {"frames_per_s": round(candidate["frames_per_s"], 1), "agreement": round(agreement, 5),
            "success": success, "won": won, "lost": lost, "mcnemar_p": round(mcnemar_p(won, lost), 4),
            "passed": agreement >= MIN_AGREEMENT and low <= success <= high}  # fmt: skip


def gate(model: str, *, task: str, frames: int = 5000, rounds: int = 1000, backends: Sequence[str] = CANDIDATES,
         models_dir: str | None = None, progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Measure `backends` against the reference for `model` on `task`; write and return the gate entry."""
    unknown = [b for b in backends if b not in CANDIDATES]
    if unknown:
        raise ValueError(f"backend {unknown[0]!r} is not one of {', '.join(CANDIDATES)}")
    models_dir = models_dir or os.path.dirname(os.path.abspath(model))
    name = os.path.splitext(os.path.basename(model))[0]
    simulator = start_simulator()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            held_out, calibration = os.path.join(tmp, "held_out"), os.path.join(tmp, "calibration")
            collect([simulator.address], task=task, frames=frames, seed=TEST.start, out=held_out, agents=16,
                    progress=False)  # fmt: skip
            collect([simulator.address], task=task, frames=CALIBRATION_FRAMES, seed=TRAIN.start, out=calibration,
                    agents=16, progress=False)  # fmt: skip
            played = episodes_of(held_out)
            figures, children = {}, {}
            try:
                for candidate in (REFERENCE, *backends):
                    backend, _, precision = candidate.partition(":")
                    started = time.perf_counter()
                    figures[candidate], child = measure(model, backend, precision or "auto", simulator.address,
                                                        task=task, rounds=played, calibration=calibration,
                                                        eval_rounds=rounds, workdir=tmp)  # fmt: skip
                    if child is not None:
                        children[candidate] = child
                    if progress:
                        print(f"gate {name}: {candidate} measured in {time.perf_counter() - started:.0f} s",
                              flush=True)  # fmt: skip
                for candidate, rate in speeds(children, np.concatenate(played)).items():
                    figures[candidate]["frames_per_s"] = rate
            finally:
                for child in children.values():
                    stop_process(child.process)
    finally:
        stop_process(simulator.process)
    reference = figures[REFERENCE]
    if "error" in reference:
        raise RuntimeError(f"the reference ({REFERENCE}) would not serve {model}: {reference['error']}")
    rows = {}
    for candidate, measured in figures.items():
        key = candidate if "error" in measured else f"{measured['backend']}:{measured['precision']}"
        rows[key] = judge(reference, measured)
    rows[REFERENCE]["passed"] = True
    entry = {"measured": datetime.date.today().isoformat(), "task": task, "frames": int(len(reference["argmax"])),
             "rounds": rounds, "reference": REFERENCE, "reference_success": rows[REFERENCE]["success"],
             "backends": rows, "choice": ":".join(filter(None, choose({"backends": rows}))) or REFERENCE}  # fmt: skip
    path = write_entry(models_dir, name, reference["version"], reference["cpu"], entry)
    return {"model": model, "gate": str(path), "cpu": reference["cpu"], **entry}
