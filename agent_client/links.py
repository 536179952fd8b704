"""The agent's two connections: a simulator session and a predictor, as small typed wrappers.

Both talk through `protocol.Client` only; neither server package (nor torch) is imported here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import Client, decode_image, encode_image
from protocol.server import CONTROL_TOKEN_ENV

TIMEOUT_ENV = "ACTIVENAV_TIMEOUT"  # seconds a link waits for a reply (`agent-client --timeout` sets it)


def default_timeout() -> float:
    """How long a link waits for one reply: $ACTIVENAV_TIMEOUT seconds, else 60."""
    raw = os.environ.get(TIMEOUT_ENV, "")
    try:
        return float(raw) if raw else 60.0
    except ValueError:
        raise ValueError(f"${TIMEOUT_ENV} is {raw!r}, not a number of seconds") from None


def require_same_world(sim: SimLink, model: dict[str, Any]) -> None:
    """Refuse to run a model (its `model_info`) in a simulator world it was not trained on."""
    trained = model.get("world", {"version": 1})
    if trained is not None and trained != sim.world:
        raise ValueError(
            f"model {model.get('name')} ({model.get('version')}) was trained on world {trained}; the simulator at "
            f"{sim.address} is world {sim.world}: retrain it on this world (RESULTS.md has the commands)"
        )


class SimLink:
    """One simulator session. `reconnect()` opens a fresh session after the server dropped this one."""

    def __init__(self, address: str, name: str = "agent", timeout: float | None = None) -> None:
        timeout = timeout or default_timeout()
        self.address = address
        self.name = name
        self.timeout = timeout
        self.client = Client.connect(address, name=name, expect="simulator", timeout=timeout)
        listing = self.client.request("list_tasks")
        self.actions: list[str] = listing["actions"]
        self.time_limits = {t["name"]: t["time_limit"] for t in listing["tasks"]}
        self.has_success = {t["name"]: t["has_success"] for t in listing["tasks"]}
        self.frame_shape = tuple(listing["frame"]["shape"])
        self.world: dict[str, Any] = listing.get("world", {"version": 1})
        self.teacher_modes: list[str] = listing["teacher_modes"]

    def time_limit(self, task: str) -> int:
        """The simulator's time limit for `task`; a clear error if it serves no such task."""
        if task not in self.time_limits:
            raise ValueError(
                f"unknown task {task!r}; the simulator at {self.address} serves {sorted(self.time_limits)}"
            )
        return self.time_limits[task]

    def reconnect(self) -> None:
        """A new connection (a new session) to the same server."""
        self.client.close()
        self.client = Client.connect(self.address, name=self.name, expect="simulator", timeout=self.timeout)

    def reset(
        self,
        task: str,
        seed: int,
        *,
        teacher: str = "memory",
        label: bool = False,
        time_limit: int | None = None,
        goal: bool = False,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start a round; the first frame and info (with `label` and `goal`, infos carry `teacher_goal`)."""
        fields: dict[str, Any] = {"task": task, "seed": seed, "teacher": teacher, "label": label}
        if goal:
            fields["goal"] = True
        if time_limit is not None:
            fields["time_limit"] = time_limit
        reply = self.client.request("reset", **fields)
        return decode_image(reply["frame"], shape=self.frame_shape), reply["info"]

    def step(self, action: str) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One action by name."""
        r = self.client.request("step", action=action)
        return decode_image(r["frame"], shape=self.frame_shape), r["reward"], r["terminated"], r["truncated"], r["info"]

    def teacher(self) -> str:
        """The teacher's action for the current state."""
        return self.client.request("teacher")["action"]

    def render_top(self, size: int = 256) -> np.ndarray:
        """The top-down view."""
        return decode_image(self.client.request("render_top", size=size)["image"], shape=(None, None, 3))

    def close(self) -> None:
        """Close the connection."""
        self.client.close()


class SimVecLink(SimLink):
    """A simulator session holding a vector of K environments, reset and stepped with one message each."""

    def reset_many(self, task: str, seeds: list[int | None], **options: Any) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """Start rounds (`options`: `send_reset_many`'s `indices`, `teacher`, `label`, `time_limit`, `goal`): without
        `indices` the vector becomes `len(seeds)` environments; with them, only those restart. The new frames
        (len(seeds), H, W, 3) and their infos."""
        return self.reset_many_reply(self.send_reset_many(task, seeds, **options))

    def send_reset_many(
        self,
        task: str,
        seeds: list[int | None],
        *,
        indices: list[int] | None = None,
        teacher: str = "memory",
        label: bool = False,
        time_limit: int | None = None,
        goal: bool = False,
    ) -> Pending:
        """`reset_many`'s request, sent without waiting: `reset_many_reply` waits for its answer (several
        sessions then work at once)."""
        fields: dict[str, Any] = {"task": task, "seeds": list(seeds), "teacher": teacher, "label": label}
        if goal:
            fields["goal"] = True
        if indices is not None:
            fields["indices"] = list(indices)
        if time_limit is not None:
            fields["time_limit"] = time_limit
        return Pending(self.client.send("reset_many", **fields), len(seeds))

    def reset_many_reply(self, pending: Pending) -> tuple[np.ndarray, list[dict[str, Any]]]:
        """The frames and infos of a `send_reset_many`."""
        reply = self.client.receive(pending.request_id)
        return decode_image(reply["frames"], shape=(pending.count, *self.frame_shape)), reply["infos"]

    def step_many(
        self, actions: list[str | None]
    ) -> tuple[np.ndarray, list[Any], list[Any], list[Any], list[dict[str, Any] | None]]:
        """One action name per environment (None: leave it). Every frame, and rewards, terminated, truncated,
        infos (None where no action was given)."""
        return self.step_many_reply(self.send_step_many(actions))

    def send_step_many(self, actions: list[str | None]) -> Pending:
        """`step_many`'s request, sent without waiting: `step_many_reply` waits for its answer."""
        return Pending(self.client.send("step_many", actions=list(actions)), len(actions))

    def step_many_reply(
        self, pending: Pending
    ) -> tuple[np.ndarray, list[Any], list[Any], list[Any], list[dict[str, Any] | None]]:
        """What `step_many` returns, for a `send_step_many`."""
        r = self.client.receive(pending.request_id)
        frames = decode_image(r["frames"], shape=(pending.count, *self.frame_shape))
        return frames, r["rewards"], r["terminated"], r["truncated"], r["infos"]


@dataclass(frozen=True)
class Pending:
    """A request sent and not yet answered: its id, and how many environments it is about."""

    request_id: int
    count: int


@dataclass(frozen=True)
class Memory:
    """What a recurrent model carries from one of an agent's frames to the next: its state row and the version
    of the model that made it (a round starts with none)."""

    state: np.ndarray
    version: str


def _with_memory(request: dict[str, Any], memory: list[Memory | None] | None,
                 taken: list[str | None] | None = None) -> dict[str, Any]:  # fmt: skip
    """`request` with the rows' state (`state`, `state_version`) when any row has one: rows without one, or
    with one from another model than the newest, start from zeros. With `taken` (one per row: the action
    performed after the row's last frame where it was not the model's answer) the rows whose state is sent
    carry theirs (`taken`); rows sent as zeros take none."""
    known = [m for m in memory or () if m is not None]
    if not known:
        return request
    version, width = known[-1].version, known[-1].state.shape[0]
    state = np.zeros((len(memory or ()), width), np.float32)
    acted: list[str | None] = [None] * len(state)
    for i, m in enumerate(memory or ()):
        if m is not None and m.version == version:
            state[i] = m.state
            acted[i] = taken[i] if taken is not None else None
    out = {**request, "state": encode_image(state), "state_version": version}
    if any(a is not None for a in acted):
        out["taken"] = acted
    return out


def _memories(reply: dict[str, Any], n: int) -> list[Memory | None]:
    """The state rows a reply carries (a recurrent model's), as each row's `Memory`; Nones otherwise."""
    if reply.get("state") is None:
        return [None] * n
    state = decode_image(reply["state"], name="state", shape=(n, None), dtype="float32")
    return [Memory(row, reply["model"]["version"]) for row in state]


class PredictorLink:
    """A connection to a prediction server. A recurrent model's state travels with each frame: pass each
    agent's last `result["memory"]` back in with its next frame (None at a round's start)."""

    def __init__(self, address: str, name: str = "agent", timeout: float | None = None) -> None:
        self.address = address
        self.client = Client.connect(address, name=name, expect="predictor", timeout=timeout or default_timeout())

    def predict(self, frame: np.ndarray, memory: Memory | None = None, taken: str | None = None) -> dict[str, Any]:
        """`action`, `probs`, `entropy`, `model` and `memory` (None for a feed-forward model) for one RGB
        frame, after the frames whose last `memory` is given; `taken`: the action performed after that frame
        where it was not the model's answer (`predict_batch`)."""
        reply = self.client.request("predict", **_with_memory({"image": encode_image(frame)}, [memory], [taken]))
        return {**reply, "memory": _memories(reply, 1)[0]}

    def predict_batch(self, frames: np.ndarray, max_batch: int | None = None,
                      memory: list[Memory | None] | None = None,
                      taken: list[str | None] | None = None,
                      scores: dict[str, Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
        """`action`, `probs`, `entropy` and `memory` for each frame of (N, H, W, 3), in order (in chunks of the
        server's `max_batch`); `memory` holds each row's last one (None: a round's first frame), and `taken`
        the action performed after that row's last frame where it was not the model's answer (None: it was;
        the server's `taken`, for a model whose state carries the action taken). `scores`, the request's
        opt-in fields (`{"scores": ["bald"], "passes": 16}`, PROTOCOL.md), adds each frame's `scores` by name."""
        step = max_batch or self.max_batch
        results: list[dict[str, Any]] = []
        for i in range(0, len(frames), step):
            rows = None if memory is None else memory[i : i + step]
            acted = None if taken is None else taken[i : i + step]
            request = {"images": encode_image(frames[i : i + step]), **(scores or {})}
            reply = self.client.request("predict_batch", **_with_memory(request, rows, acted))
            got = reply["results"]
            results += [{**r, "memory": m} for r, m in zip(got, _memories(reply, len(got)), strict=True)]
        return results

    @property
    def max_batch(self) -> int:
        """The server's largest batch (from its `hello` limits)."""
        return int(self.client.server_info.get("limits", {}).get("max_batch", 16))

    def load_model(self, path: str, token: str | None = None) -> dict[str, Any]:
        """Hot-swap the served model (path relative to the predictor's models directory); `token`, default
        $ACTIVENAV_CONTROL_TOKEN, is sent when there is one (a predictor started with --control-token wants it)."""
        token = token if token is not None else os.environ.get(CONTROL_TOKEN_ENV)
        return self.client.request("load_model", path=path, **({"token": token} if token else {}))

    def model_info(self) -> dict[str, Any]:
        """The serving model's metadata."""
        return self.client.request("model_info")

    def close(self) -> None:
        """Close the connection."""
        self.client.close()
