"""Any policy on the paper's protocol: a callable of one's own evaluated as `agent-client evaluate` evaluates our
models, on the same seeds, in lock-step against a simulator server, with no prediction server.

    from agent_client import evaluate_policy

    summary = evaluate_policy(lambda frames: model.predict(frames, deterministic=True)[0], "reach_flag", 100)

`policy(frames)` maps a batch of frames, (N, 90, 120, 3) uint8 as the environment renders them, to N actions:
names (`forward`, `turn_left`, ...) or the environment's indices (0 forward, 1 backward, 2 turn_left,
3 turn_right; Stable-Baselines3's `model.predict` gives these). A policy with a memory takes the rows' states
too, `policy(frames, states)` → `(actions, states)`: `states[i]` is what it returned for row i's last frame,
None at a round's first frame; the states are the policy's own objects, never sent anywhere.
"""

from __future__ import annotations

import contextlib
import inspect
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from agent_client.evaluate import evaluate
from agent_client.launcher import Stack

ENV_ACTIONS = ("forward", "backward", "turn_left", "turn_right")  # the Gymnasium env's Discrete(4) indices


class PolicyLink:
    """A callable policy where `evaluate` wants a predictor link: `predict_batch` calls it (one call at a time:
    several vectors share it), `model_info` names it. Its world is None: it is not checked against the
    simulator's."""

    def __init__(self, policy: Callable[..., Any], name: str = "policy") -> None:
        if not callable(policy):
            raise ValueError(f"a policy is a callable from frames to actions, got {type(policy).__name__}")
        parameters = inspect.signature(policy).parameters.values()
        positional = [p for p in parameters if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        self.stateful = len(positional) >= 2 or any(p.kind == p.VAR_POSITIONAL for p in parameters)
        self.policy = policy
        self.name = name
        self.lock = threading.Lock()

    def model_info(self) -> dict[str, Any]:
        """What `evaluate` reads of a model: its name, no version, no world (not checked)."""
        return {"name": self.name, "version": None, "world": None, "state_size": 0}

    def predict_batch(self, frames: np.ndarray, max_batch: int | None = None, memory: Sequence[Any] | None = None,
                      taken: Sequence[str | None] | None = None) -> list[dict[str, Any]]:  # fmt: skip
        """The policy's action for each frame (and with a memory its state, as `memory`)."""
        with self.lock:
            if self.stateful:
                actions, states = self.policy(frames, list(memory) if memory is not None else [None] * len(frames))
            else:
                actions, states = self.policy(frames), [None] * len(frames)
        names = [action_name(a) for a in np.asarray(actions).reshape(-1).tolist()]
        if len(names) != len(frames) or len(states) != len(frames):
            raise ValueError(f"the policy answered {len(names)} actions and {len(states)} states for "
                             f"{len(frames)} frames")  # fmt: skip
        return [{"action": a, "memory": s} for a, s in zip(names, states, strict=True)]

    def close(self) -> None:
        """Nothing to close."""


def action_name(action: Any) -> str:
    """An action as a name: a name of `ENV_ACTIONS` as it is, an index of the env's `Discrete(4)` as its name;
    anything else is a `ValueError` naming it."""
    if isinstance(action, str) and action in ENV_ACTIONS:
        return action
    if isinstance(action, (int, np.integer)) and not isinstance(action, bool) and 0 <= action < len(ENV_ACTIONS):
        return ENV_ACTIONS[int(action)]
    raise ValueError(f"the policy answered {action!r}: an action is one of {list(ENV_ACTIONS)} or its index 0..3")


def evaluate_policy(policy: Callable[..., Any], task: str, rounds: int = 100, seed: int | None = None, *,
                    sim: str | list[str] | None = None, agents: int = 16, out: str | None = None,
                    resume: bool = False, time_limit_fraction: float = 1.0, teacher: str = "memory",
                    progress: bool = True, name: str = "policy") -> dict[str, Any]:  # fmt: skip
    """`policy` (the module docstring) plays `rounds` rounds of `task` from `seed` (default: the evaluation
    seeds, `agent_client.seeds.EVAL`), the teacher the same seeds, on the simulator(s) at `sim` (default: one
    started here and stopped afterwards); returns `evaluate`'s summary (success with its Wilson interval, or
    disks eaten, beside the teacher's), and writes the rounds to `out` as `evaluate` does, so `agent-client
    compare` puts them beside our models'."""
    from agent_client.seeds import EVAL

    link = PolicyLink(policy, name)
    sims = [sim] if isinstance(sim, str) else list(sim or [])
    with Stack(None) if not sims else contextlib.nullcontext() as stack:
        sims = sims or [stack.simulator]
        summary = evaluate(sims, link, task=task, rounds=rounds, seed=EVAL.start if seed is None else seed,
                           agents=agents, time_limit_fraction=time_limit_fraction, teacher=teacher, out=out,
                           resume=resume, progress=progress)  # fmt: skip
    summary["policy"] = name
    return summary
