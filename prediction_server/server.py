"""The prediction server: one model, many agents, dynamic batching, hot swap.

Ops (see PROTOCOL.md): `hello`, `predict`, `predict_batch`, `model_info`, `load_model`, `stats`.
"""

from __future__ import annotations

import asyncio
import functools
import hmac
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from prediction_server.backends import BACKENDS, build, cpu_key, gate_entry
from prediction_server.batcher import Batcher
from prediction_server.inference import DEFAULT_PASSES, PASSES, SCORES, Model, Prediction
from prediction_server.modelfile import ModelBytes, ModelFileError, build_model, check_model, read_model_bytes
from prediction_server.onnxmodel import OnnxBytes, OnnxModel, read_onnx_bytes
from protocol import ErrorCode, ProtocolError, Server, Session, decode_image, encode_image
from protocol.envelope import field
from protocol.errors import bad_argument
from protocol.gates import choose
from protocol.security import is_loopback

LOAD_DEADLINE_S = 30.0  # longest a load_model may spend reading and checking its file


class PredictionServer(Server):
    """Serves a `Model` through a `Batcher`; `load_model` swaps it for another from `models_dir`."""

    kind = "predictor"

    def __init__(
        self,
        model: Model | str | os.PathLike[str],
        *,
        models_dir: str | os.PathLike[str],
        max_batch: int = 64,
        max_wait_ms: float = 2.0,
        precision: str = "auto",
        threads: int | None = None,
        model_control: bool = False,
        control_token: str | None = None,
        device: str = "cpu",
        backend: str = "torch",
        calibration: np.ndarray | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if backend not in ("auto", *BACKENDS):
            raise ValueError(f"backend {backend!r} is not auto or one of {', '.join(BACKENDS)}")
        self.model_control = model_control  # load_model on at all (Triton's explicit model control)
        self.control_token = control_token or None  # then, if set, load_model must carry it
        self.exposed = False  # bound beyond loopback (set by `start`)
        self.models_dir = Path(models_dir).resolve()
        self.batcher = Batcher(None, max_batch=max_batch, max_wait_ms=max_wait_ms)  # type: ignore[arg-type]
        if threads:
            self.batcher.call(torch.set_num_threads, threads)
        self.cpu = self.batcher.call(cpu_key)  # as the inference thread sees it (its torch threads), once
        # how every model it loads runs (a hot swap's too): `backends`
        self.build = functools.partial(_build_and_warm, precision=precision, device=device, backend=backend,
                                       calibration=calibration, cpu=self.cpu)  # fmt: skip
        if not isinstance(model, Model):
            path = Path(model)
            model = self.batcher.call(self.build, read_served(path, self.models_dir), self.models_dir)
        self.batcher.swap(model)
        self._swap_lock: asyncio.Lock | None = None
        for op in ("predict", "predict_batch", "model_info", "load_model", "stats"):
            self.register(op, getattr(self, f"op_{op}"))

    async def start(self, host: str = "127.0.0.1", port: int = 0, *, reuse_port: bool = False) -> tuple[str, int]:
        """Start the batch loop, then accept connections; beyond loopback with model control and no token,
        warn on stderr (control ops are then refused)."""
        self.batcher.start()
        self._swap_lock = asyncio.Lock()
        address = await super().start(host, port, reuse_port=reuse_port)
        self.exposed = not is_loopback(address[0])
        if self.exposed and self.model_control and not self.control_token:
            print(f"predictor: bound to {address[0]}, beyond loopback, with --model-control but no --control-token: "
                  "anyone who reaches it could swap the model, so load_model is refused", file=sys.stderr,
                  flush=True)  # fmt: skip
        return address

    async def on_shutdown(self) -> None:
        """Stop the batch loop."""
        await self.batcher.stop()

    def limits(self) -> dict[str, Any]:
        """Adds the batch limit, the frame shape, and whether `load_model` is allowed (and needs a token)."""
        return {
            **super().limits(),
            "max_batch": self.batcher.max_batch,
            "frame_shape": list(self.batcher.model.frame_shape),
            "model_control": self._control_refusal() is None,
            "control_token": bool(self.control_token),
        }

    @property
    def model(self) -> Model:
        """The model serving now."""
        return self.batcher.model

    # --- ops --------------------------------------------------------------------------------------------

    async def op_predict(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """One frame → action, probs, entropy, model (and a recurrent model's `state`)."""
        frame = decode_image(request.get("image"), name="image", shape=self.model.frame_shape)
        return await self._predict(session, request, frame[None], single=True)

    async def op_predict_batch(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """N frames (N, H, W, 3) → one result per frame (and a recurrent model's `state`, N rows)."""
        frames = decode_image(request.get("images"), name="images", shape=(None, *self.model.frame_shape))
        if not 1 <= len(frames) <= self.batcher.max_batch:
            raise bad_argument(f"images holds {len(frames)} frames; send 1 to {self.batcher.max_batch}")
        return await self._predict(session, request, frames, single=False)

    async def _predict(self, session: Session, request: dict[str, Any], frames: Any, single: bool) -> dict[str, Any]:
        """The batcher's answer for `frames`, with the state rows the request carries (`state`, and
        `state_version`: the model that made them) checked against the serving model."""
        state, version = None, None
        if request.get("state") is not None:
            version = field(request, "state_version", str)
            state = decode_image(request["state"], name="state", shape=(len(frames), None), dtype="float32")
            if not np.isfinite(state).all():
                raise bad_argument("state holds NaN or infinite values")
            serving = self.model
            if version == serving.version and state.shape[1] != serving.state_size:
                raise bad_argument(f"state has {state.shape[1]} columns; model {serving.name} {serving.version} "
                                   f"carries {serving.state_size}")  # fmt: skip
            taken = request.get("taken")
            if taken is not None:
                if not isinstance(taken, list) or not all(a is None or isinstance(a, str) for a in taken):
                    raise bad_argument("taken must be a list of action names or nulls, one per frame")
                if version == serving.version:  # another model's state starts from zeros: nothing to set
                    try:
                        state = serving.with_taken(state, taken)
                    except ValueError as exc:
                        raise bad_argument(str(exc)) from None
        elif request.get("taken") is not None:
            raise bad_argument("taken sets the action in a state: send it with the state rows it changes")
        scores, passes = _asked_scores(request)
        try:
            prediction, model, reset, scored = await self.batcher.predict(frames, id(session), state, version,
                                                                          scores, passes)  # fmt: skip
        except ValueError as exc:  # the model cannot give the scores asked for
            raise bad_argument(str(exc)) from None
        results = _results(prediction, model)
        if scores:
            columns = {name: values.tolist() for name, values in scored.items()}
            for i, result in enumerate(results):
                result["scores"] = {name: values[i] for name, values in columns.items()}
        reply: dict[str, Any] = results[0] if single else {"results": results}
        reply["model"] = {"name": model.name, "version": model.version}
        if prediction.state is not None:
            reply["state"] = encode_image(np.ascontiguousarray(prediction.state, dtype=np.float32))
            reply["state_reset"] = reset
        return reply

    def op_model_info(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """The serving model's name, version, network, actions, input, training metadata, how it runs
        (`backend`, `precision`) and on which CPU (`cpu`, as the gates key it)."""
        return {**self.model.info(), "cpu": self.cpu}

    def _control_refusal(self) -> str | None:
        """Why control ops are refused on this server, or None when they are allowed (with the token, if set)."""
        if not self.model_control:
            return "load_model is off on this predictor (start it with --model-control to allow it)"
        if self.exposed and not self.control_token:
            return "load_model is refused: this predictor is bound beyond loopback without a --control-token"
        return None

    def _authorize(self, request: dict[str, Any]) -> None:
        refusal = self._control_refusal()
        if refusal:
            raise ProtocolError(ErrorCode.NOT_ALLOWED, refusal)
        if self.control_token:
            token = request.get("token")
            if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self.control_token.encode()):
                raise ProtocolError(ErrorCode.NOT_ALLOWED, "load_model needs this predictor's control token "
                                    "(field 'token'; the agent sends $ACTIVENAV_CONTROL_TOKEN)")  # fmt: skip

    async def op_load_model(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """Load, validate and warm up a model from the models directory, then swap it in between batches."""
        self._authorize(request)
        path = self._confined(field(request, "path", str))
        assert self._swap_lock is not None
        async with self._swap_lock:
            previous = self.model
            try:
                # read off the inference thread (a slow disk stalls no batch), then checked and built there (torch
                # on a second thread would slow every batch: `check_model`)
                try:
                    raw = await asyncio.wait_for(asyncio.to_thread(read_served, path, self.models_dir),
                                                 LOAD_DEADLINE_S)  # fmt: skip
                except TimeoutError:
                    raise ModelFileError(f"reading {path} took longer than {LOAD_DEADLINE_S:g} s") from None
                model = await self.batcher.run(self.build, raw, self.models_dir)
            except ModelFileError as exc:
                message = f"{exc}; still serving {previous.name} {previous.version}"
                raise ProtocolError(ErrorCode.MODEL_ERROR, message) from None
            if model.frame_shape != previous.frame_shape:
                raise ProtocolError(
                    ErrorCode.MODEL_ERROR,
                    f"{path.name} takes frames {model.frame_shape}, the serving model {previous.frame_shape}; "
                    "agents would break, so it was not swapped in",
                )
            self.batcher.swap(model)
        self.counters["swaps"] += 1
        return {"model": model.info(), "previous": {"name": previous.name, "version": previous.version}}

    def op_stats(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """Requests, errors, batching and latency figures."""
        errors = {k.split(".", 1)[1]: v for k, v in self.counters.items() if k.startswith("error.")}
        return {
            "requests": self.counters["requests"],
            "errors": errors,
            "connections": self.counters["connections"],
            "swaps": self.counters["swaps"],
            "model": {"name": self.model.name, "version": self.model.version},
            **self.batcher.stats(),
        }

    def _confined(self, raw: str) -> Path:
        if "\0" in raw or len(raw) > 4096:
            raise bad_argument("model path holds a NUL byte or is longer than 4096 characters")
        path = (self.models_dir / raw).resolve()
        if os.path.commonpath([path, self.models_dir]) != str(self.models_dir):
            raise bad_argument(f"model path {raw!r} is outside the models directory {self.models_dir}")
        return path


def read_served(path: Path, models_dir: Path) -> ModelBytes | OnnxBytes:
    """A model file read and checked, not yet built: ours (`.safetensors`) or an ONNX file (`.onnx`)."""
    if path.suffix == ".onnx":
        return read_onnx_bytes(path, models_dir)
    return read_model_bytes(path)


def _build_and_warm(raw: ModelBytes | OnnxBytes, models_dir: Path, *, precision: str, device: Any, backend: str,
                    calibration: np.ndarray | None, cpu: str) -> Model | OnnxModel:  # fmt: skip
    """On the inference thread: the weights checked, the network built on `backend` and run once (an ONNX
    file: in ONNX Runtime, fp32, on the CPU). `auto` serves what this model's gate chose for this CPU
    (`backends.choose`; int8 only with `calibration` frames), else `torch`."""
    if isinstance(raw, OnnxBytes):
        if backend not in ("auto", "torch", "onnx"):
            raise ModelFileError(f"{raw.path.name} is an ONNX file: it runs in ONNX Runtime as it is, not on {backend}")
        model: Model | OnnxModel = OnnxModel(raw, torch.get_num_threads())
        model.warm_up()
        return model
    data = check_model(raw)
    name = raw.path.stem
    if backend == "auto":
        skip = () if calibration is not None else ("int8",)
        backend, chosen = choose(gate_entry(models_dir, name, data.version, cpu), skip)
        precision = chosen or precision
    try:
        return build(build_model(data), data.spec, data.version, name, backend, precision, device, calibration)
    except ImportError as exc:
        raise ModelFileError(f"the {backend} backend needs the onnx extra ({exc.name} is missing)") from None


def _asked_scores(request: dict[str, Any]) -> tuple[tuple[str, ...], int]:
    """The request's `scores` (names of `inference.SCORES`; none when absent) and `passes` (bald's dropout
    masks, default 16), checked."""
    names = request.get("scores")
    if names is None:
        return (), 0
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or not names:
        raise bad_argument(f"scores must be a non-empty list of score names, some of {', '.join(SCORES)}")
    unknown = [n for n in names if n not in SCORES]
    if unknown:
        raise bad_argument(f"no score {unknown[0]!r}; the scores are {', '.join(SCORES)}")
    passes = request.get("passes", DEFAULT_PASSES)
    if isinstance(passes, bool) or not isinstance(passes, int) or not PASSES[0] <= passes <= PASSES[1]:
        raise bad_argument(f"passes must be an integer from {PASSES[0]} to {PASSES[1]}, got {passes!r}")
    return tuple(dict.fromkeys(names)), passes


def _results(prediction: Prediction, model: Model) -> list[dict[str, Any]]:
    """One result per frame: the action, its probabilities by name, the entropy (one conversion of each array
    to Python floats for the batch, not one per number)."""
    names = model.spec.action_names
    return [{"action": action, "probs": dict(zip(names, probs, strict=True)), "entropy": entropy}
            for action, probs, entropy in zip(prediction.actions, prediction.probs.tolist(),
                                              prediction.entropy.tolist(), strict=True)]  # fmt: skip
