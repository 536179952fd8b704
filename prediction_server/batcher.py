"""Dynamic batching: many connections, one model, one inference thread.

Requests queue up as `(frames, state, future)`. The batch loop takes what is queued (up to `max_batch` frames);
if fewer clients are in the batch than have been active recently, it waits up to `max_wait_ms` for the
others — waiting only when it can help. Inference runs in a worker thread, so the event loop keeps
reading and answering connections meanwhile. The model is read once per batch, so `swap()` takes effect
between batches and never inside one. A recurrent model's state rows travel with their frames: a request's
state is used when it came from the model that serves its batch (`state_version`), and is zeros otherwise
(no state sent, or a swap in between: the reply then says `state_reset`).

All torch work of the server (loading, warm-up, inference) runs on that one thread: with OpenMP, every
native thread that calls torch gets its own team of spinning workers, and two teams on two cores made
each forward pass ~1.8x slower (measured: 2.8 ms instead of 1.55 ms at batch 1).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from prediction_server.inference import Model, Prediction

T = TypeVar("T")
ACTIVE_WINDOW_S = 1.0  # a client that sent a request this recently counts as active


@dataclass
class _Request:
    frames: np.ndarray
    client: int
    future: asyncio.Future[tuple[Prediction, Model, bool]]
    state: np.ndarray | None = None  # (N, state_size) float32, from the model of version `state_version`
    state_version: str | None = None
    scores: tuple[str, ...] = ()  # the uncertainty scores asked for (`inference.SCORES`), over `passes` masks
    passes: int = 0
    queued_at: float = field(default_factory=time.perf_counter)

    def state_for(self, model: Model) -> np.ndarray | None:
        """This request's state rows if `model` made them, else None (start from zeros)."""
        if self.state is None or self.state_version != model.version or self.state.shape[1:] != (model.state_size,):
            return None
        return self.state


class Batcher:
    """Batches `predict` calls from many clients onto `model`."""

    def __init__(self, model: Model, max_batch: int = 64, max_wait_ms: float = 2.0, samples: int = 10_000) -> None:
        self.model = model
        self.max_batch = max_batch
        self.max_wait = max_wait_ms / 1000
        self.queue: collections.deque[_Request] = collections.deque()
        self.executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self.last_seen: dict[int, float] = {}
        self.batch_sizes: collections.Counter[int] = collections.Counter()
        self.queue_times: collections.deque[float] = collections.deque(maxlen=samples)
        self.compute_times: collections.deque[float] = collections.deque(maxlen=samples)
        self.batches = 0
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task[None] | None = None

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run `fn(*args)` on the inference thread and wait for it (start-up, before the loop runs)."""
        return self.executor.submit(fn, *args).result()

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run `fn(*args)` on the inference thread, between batches."""
        return await asyncio.get_running_loop().run_in_executor(self.executor, fn, *args)

    def start(self) -> None:
        """Start the batch loop on the running event loop."""
        self._wake = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._loop())

    async def stop(self) -> None:
        """Stop the loop and the worker thread."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.executor.shutdown(wait=True)

    def swap(self, model: Model) -> None:
        """Serve `model` from the next batch on."""
        self.model = model

    async def predict(self, frames: np.ndarray, client: int, state: np.ndarray | None = None,
                      state_version: str | None = None, scores: tuple[str, ...] = (),
                      passes: int = 0) -> tuple[Prediction, Model, bool, dict[str, np.ndarray]]:  # fmt: skip
        """Queue frames (N, H, W, 3) from `client`, with a recurrent model's state rows (N, state_size) and the
        version of the model that made them, and the uncertainty `scores` it asks for; resolves to the
        prediction, the model that made it, whether a state that was sent could not be used (another model made
        it), and the scores by name ((N,) each). A model that cannot give the scores fails this request alone,
        with its `ValueError`."""
        future: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self.queue.append(_Request(frames, client, future, state, state_version, scores, passes))
        self.last_seen[client] = time.monotonic()
        assert self._wake is not None
        self._wake.set()
        return await future

    def active_clients(self) -> int:
        """Clients seen within the last second."""
        now = time.monotonic()
        for client in [c for c, t in self.last_seen.items() if now - t > ACTIVE_WINDOW_S]:
            del self.last_seen[client]
        return len(self.last_seen)

    async def _loop(self) -> None:
        assert self._wake is not None
        loop = asyncio.get_running_loop()
        while True:
            if not self.queue:
                self._wake.clear()
                await self._wake.wait()
                continue  # re-check: the wake-up may have come with nothing queued
            if self.max_wait > 0 and self._pending_frames() < self.max_batch:
                deadline = loop.time() + self.max_wait
                while (
                    self._pending_frames() < self.max_batch
                    and len({r.client for r in self.queue}) < self.active_clients()
                    and loop.time() < deadline
                ):
                    self._wake.clear()
                    try:
                        async with asyncio.timeout(deadline - loop.time()):
                            await self._wake.wait()
                    except TimeoutError:
                        break
            batch: list[_Request] = []
            count = 0
            while self.queue and (not batch or count + len(self.queue[0].frames) <= self.max_batch):
                request = self.queue.popleft()
                batch.append(request)
                count += len(request.frames)
            model = self.model
            frames = batch[0].frames if len(batch) == 1 else np.concatenate([r.frames for r in batch])
            states = [r.state_for(model) for r in batch] if model.state_size else []
            state = None
            if any(s is not None for s in states):
                state = np.concatenate([np.zeros((len(r.frames), model.state_size), np.float32) if s is None else s
                                        for r, s in zip(batch, states, strict=True)])  # fmt: skip
            started = time.perf_counter()
            try:
                prediction, scored = await loop.run_in_executor(self.executor, _infer, model, frames, state, batch)
            except Exception as exc:
                for request in batch:
                    if not request.future.done():
                        request.future.set_exception(exc)
                continue
            finished = time.perf_counter()
            self.batches += 1
            self.batch_sizes[count] += 1
            self.compute_times.append(finished - started)
            offset = 0
            for j, request in enumerate(batch):
                n = len(request.frames)
                self.queue_times.append(started - request.queued_at)
                part = prediction.rows(offset, offset + n)
                offset += n
                reset = bool(model.state_size) and request.state is not None and states[j] is None
                if request.future.done():
                    continue
                if isinstance(scored.get(j), Exception):
                    request.future.set_exception(scored[j])
                else:
                    request.future.set_result((part, model, reset, scored.get(j, {})))

    def _pending_frames(self) -> int:
        return sum(len(r.frames) for r in self.queue)

    def stats(self) -> dict:
        """Batch-size histogram, queue depth, and p50/p95/p99 of queue and compute time (ms)."""

        def percentiles(samples: collections.deque[float]) -> dict[str, float]:
            if not samples:
                return {"p50": 0.0, "p95": 0.0, "p99": 0.0}
            arr = np.asarray(samples) * 1000
            return {f"p{q}": round(float(np.percentile(arr, q)), 3) for q in (50, 95, 99)}

        return {
            "batches": self.batches,
            "batch_sizes": {str(k): v for k, v in sorted(self.batch_sizes.items())},
            "queue_depth": self._pending_frames(),
            "queue_ms": percentiles(self.queue_times),
            "compute_ms": percentiles(self.compute_times),
        }


def _infer(model: Model, frames: np.ndarray, state: np.ndarray | None,
           batch: list[_Request]) -> tuple[Prediction, dict[int, Any]]:  # fmt: skip
    """One batch's prediction, and the scores of each request that asked for them (by its index in `batch`: the
    scores by name, or the `ValueError` of a model that cannot give them)."""
    prediction = model.predict(frames, state, keep_hidden=any(r.scores for r in batch))
    scored: dict[int, Any] = {}
    offset = 0
    for j, request in enumerate(batch):
        n = len(request.frames)
        if request.scores:
            try:
                part = prediction.rows(offset, offset + n)
                if part.hidden is None:
                    raise ValueError(model.score_refusal(list(request.scores)) or "no hidden layer was kept")
                scored[j] = model.scores(request.frames, part.hidden, list(request.scores), request.passes)
            except ValueError as exc:
                scored[j] = exc
        offset += n
    return prediction, scored
