"""Any policy on the paper's protocol: a callable evaluated as our models are, with no prediction server."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent_client import evaluate_policy
from agent_client.evaluate import evaluate, load_records
from agent_client.launcher import Stack
from tests.test_agent_e2e import init_model

SHORT = {"task": "reach_flag", "rounds": 6, "seed": 1_000_000, "agents": 3, "time_limit_fraction": 0.2,
         "progress": False}  # fmt: skip


def test_a_wrapped_model_plays_exactly_the_rounds_evaluate_plays(tmp_path: Path) -> None:
    from prediction_server.inference import Model

    path = init_model(tmp_path / "m.safetensors", network="small_cnn", seed=2)
    with Stack(str(path), predictor_args=["--precision", "fp32"]) as stack:
        served = evaluate([stack.simulator], stack.predictor, out=str(tmp_path / "served.jsonl"), **SHORT)
        model = Model.from_file(path, "fp32")  # the same network, in this process, as a plain callable
        mine = evaluate_policy(lambda frames: model.predict(frames).actions, sim=stack.simulator,
                               out=str(tmp_path / "mine.jsonl"), **SHORT)  # fmt: skip
    rounds = [load_records(str(tmp_path / f"{n}.jsonl")) for n in ("served", "mine")]
    as_played = [sorted((r.seed, r.success, r.frames, r.score, r.collisions, r.teacher_frames) for r in rs)
                 for rs in rounds]  # fmt: skip
    assert as_played[0] == as_played[1] and len(as_played[0]) == 6
    assert mine["rounds"] == 6 and mine["success_rate"] == served["success_rate"] and mine["policy"] == "policy"


def test_a_policy_with_a_memory_and_env_indices_and_a_bad_answer(tmp_path: Path) -> None:
    seen = []

    def spin_then_walk(frames: np.ndarray, states: list) -> tuple[list[int], list[int]]:
        """Turn left for a round's first 3 frames, then walk: the env's indices, a state of its own."""
        assert frames.shape[1:] == (90, 120, 3) and frames.dtype == np.uint8
        counts = [0 if s is None else s + 1 for s in states]
        seen.extend(counts)
        return [2 if c < 3 else 0 for c in counts], counts

    with Stack(None) as stack:
        summary = evaluate_policy(spin_then_walk, sim=stack.simulator, **{**SHORT, "rounds": 2, "agents": 2})
        assert summary["rounds"] == 2 and 0 in seen and max(seen) >= 3  # the states came back, round by round
        with pytest.raises(RuntimeError, match="the policy answered 'jump'"):
            evaluate_policy(lambda frames: ["jump"] * len(frames), sim=stack.simulator, **SHORT)
