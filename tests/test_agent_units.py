"""Unit tests of the agent client's pieces: the entropy gate, the strategies, the interval, the curve."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from agent_client.active import should_query
from agent_client.evaluate import RoundRecord, success_curve, summarise
from agent_client.stats import wilson_interval


def test_the_agent_imports_neither_server_nor_torch() -> None:
    code = (
        "import sys, agent_client.cli, agent_client.collect, agent_client.evaluate, agent_client.active, "
        "agent_client.demo, agent_client.remote_env, agent_client.launcher;"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'simulator_server', 'prediction_server')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_entropy_gate_uses_the_original_sign() -> None:
    rng = np.random.default_rng(0)
    assert should_query("entropy", 1.0, 0.9, rng, 0.0)
    assert not should_query("entropy", 0.9, 0.9, rng, 1.0)  # strictly above beta
    assert not should_query("entropy", 0.1, 0.9, rng, 1.0)


def test_random_queries_at_the_given_rate_and_dagger_always() -> None:
    rng = np.random.default_rng(1)
    asked = sum(should_query("random", 0.0, 0.9, rng, 0.3) for _ in range(20_000))
    assert 0.28 < asked / 20_000 < 0.32
    assert all(should_query("dagger", 0.0, 0.9, rng, 0.0) for _ in range(10))
    with pytest.raises(ValueError, match="strategy"):
        should_query("oracle", 0.0, 0.9, rng, 0.0)


@pytest.mark.parametrize(("k", "n"), [(0, 10), (5, 10), (10, 10), (962, 1000), (1, 1)])
def test_wilson_interval_contains_the_rate_and_narrows(k: int, n: int) -> None:
    low, high = wilson_interval(k, n)
    assert 0 <= low <= k / n <= high <= 1
    wide = wilson_interval(k, n)
    narrow = wilson_interval(k * 10, n * 10)
    assert narrow[1] - narrow[0] < wide[1] - wide[0]


def test_wilson_interval_known_value() -> None:
    low, high = wilson_interval(962, 1000)
    assert low == pytest.approx(0.9482, abs=1e-3) and high == pytest.approx(0.9725, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_and_success_curve() -> None:
    records = [
        RoundRecord(0, 0, True, 50, 0, 1, True, 40, 0),
        RoundRecord(1, 1, True, 200, 0, 0, True, 100, 0),
        RoundRecord(2, 2, False, 400, 0, 2, True, 300, 0),
    ]
    s = summarise(records, "reach_flag", True, 400)
    assert s["success_rate"] == pytest.approx(2 / 3) and s["teacher_success_rate"] == 1.0
    assert s["mean_frames_to_success"] == 125 and s["collisions_per_round"] == 1.0
    curve = success_curve(records, 400, [0.125, 0.5, 1.0])
    assert [r["success_rate"] for r in curve] == pytest.approx([1 / 3, 2 / 3, 2 / 3])
    assert [r["teacher_success_rate"] for r in curve] == pytest.approx([1 / 3, 2 / 3, 1.0])
