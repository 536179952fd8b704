"""Query strategies (`agent_client.strategies`): each rule queries exactly the frames it selects, on a seeded toy
predictor against a real simulator, with the label budget exact and the teacher's interventions counted; a
strategy written as a stranger would registers and runs the same way."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

from agent_client.active import ActiveConfig, act_and_query
from agent_client.launcher import start_simulator, stop_process
from agent_client.links import SimVecLink
from agent_client.strategies import STRATEGIES, Strategy, make_strategy, register_strategy
from protocol.dataset import DatasetWriter, load_dataset

NAMES = ("turn_left", "turn_right", "forward")


class ToyPredictor:
    """Seeded random probabilities for every frame (a Dirichlet draw), logged in the order asked, with whether
    the frame starts a round (the agent sends no memory: it answers one, which a new round drops), and, where a
    request asks for them, seeded scores by name (an exponential draw, mean 0.03); it keeps what was asked."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.answers: list[dict[str, Any]] = []
        self.asked: list[dict[str, Any] | None] = []

    def predict_batch(self, frames: np.ndarray, memory: Any = None, taken: Any = None,
                      scores: dict[str, Any] | None = None) -> list[dict[str, Any]]:  # fmt: skip
        out = []
        self.asked.append(scores)
        for i, frame in enumerate(frames):
            p = self.rng.dirichlet([0.6, 0.6, 0.6])
            answer = {"action": NAMES[int(p.argmax())], "probs": dict(zip(NAMES, p.tolist(), strict=True)),
                      "entropy": float(-(p * np.log(p)).sum()), "memory": "seen", "frame": frame.copy(),
                      "agent": i, "first": memory is None or memory[i] is None}  # fmt: skip
            if scores:
                answer["scores"] = {name: float(self.rng.exponential(0.03)) for name in scores["scores"]}
            out.append(answer)
        self.answers += out
        return out


@pytest.fixture(scope="module")
def simulator() -> Iterator[str]:
    child = start_simulator()
    yield child.address
    stop_process(child.process)


def play(simulator: str, tmp_path: Path, strategy: str, budget: int, params: dict | None = None) -> tuple:
    """act_and_query with the toy predictor: its answers in visiting order, the result, the data set."""
    cfg = ActiveConfig(task="reach_flag", data="", run_dir=str(tmp_path), agents=4, labels_per_iteration=budget,
                       strategy=strategy, params=tuple((params or {}).items()), seed=3)  # fmt: skip
    toy = ToyPredictor(7)
    link = SimVecLink(simulator)
    try:
        writer = DatasetWriter(tmp_path / strategy, action_names=link.actions, frame_shape=link.frame_shape)
        result = act_and_query(link, toy, writer, cfg, 1, progress=False)  # type: ignore[arg-type]
    finally:
        link.close()
    samples, _ = load_dataset(tmp_path / strategy)
    wanted = make_strategy(strategy, np.random.default_rng(0), cfg.beta, params).request()
    assert all(asked == wanted for asked in toy.asked)  # every request carried the strategy's opt-in fields
    return toy.answers[: result["visited"]], result, samples


@pytest.mark.parametrize(("name", "rule"), [
    ("entropy", lambda a: a["entropy"] > 0.9),
    ("margin", lambda a: np.subtract(*sorted(a["probs"].values(), reverse=True)[:2]) < 0.2),
    ("dagger", lambda a: True),
    ("ensemble", lambda a: a["scores"]["disagreement"] > 0.02),
    ("bald", lambda a: a["scores"]["bald"] > 0.005),
])  # fmt: skip
def test_a_rule_queries_exactly_the_frames_it_selects_within_an_exact_budget(
    simulator: str, tmp_path: Path, name: str, rule: Any
) -> None:
    answers, result, samples = play(simulator, tmp_path, name, budget=25)
    chosen = [a for a in answers if rule(a)]
    assert result["queried"] == len(samples) == len(chosen) == 25  # the budget, exactly
    np.testing.assert_array_equal(samples.frames, np.stack([a["frame"] for a in chosen]))
    assert 1 <= result["interventions"] <= 25
    assert name != "dagger" or result["visited"] == 25  # dagger labels every frame it visits


def test_the_gated_strategy_drives_runs_that_open_above_beta_and_close_below_close(simulator: str,
                                                                                   tmp_path: Path) -> None:  # fmt: skip
    answers, result, samples = play(simulator, tmp_path, "gated", budget=40, params={"close": 0.7})
    assert result["queried"] == len(samples) == 40
    # the rule replayed on the answers, agent by agent in visiting order: the same frames
    driving: dict[int, int] = {}
    chosen = []
    for answer in answers:
        agent, h = answer["agent"], answer["entropy"]
        if answer["first"]:
            driving.pop(agent, None)
        if agent not in driving and h <= 0.9:
            continue
        driving[agent] = driving.get(agent, 0) + 1
        chosen.append(answer)
        if driving[agent] >= 5 and h < 0.7:
            del driving[agent]
    np.testing.assert_array_equal(samples.frames, np.stack([a["frame"] for a in chosen[:40]]))
    assert result["interventions"] < 40 / 5 + 4  # runs of at least 5 frames (the last ones cut by the budget)
    with pytest.raises(ValueError, match="at most beta"):
        make_strategy("gated", np.random.default_rng(0), 0.5, {"close": 0.8})


def test_random_queries_at_entropys_running_rate_and_the_others_refuse_bad_input(simulator: str,
                                                                                  tmp_path: Path) -> None:  # fmt: skip
    answers, result, samples = play(simulator, tmp_path, "random", budget=30)
    above = np.mean([a["entropy"] > 0.9 for a in answers])
    assert len(samples) == result["queried"] == 30 and 0.4 * above < 30 / len(answers) < 2.5 * above
    with pytest.raises(ValueError, match="not one of"):
        make_strategy("oracle", np.random.default_rng(0), 0.9)
    with pytest.raises(ValueError, match="no parameter 'margn'"):
        make_strategy("margin", np.random.default_rng(0), 0.9, {"margn": 0.1})
    with pytest.raises(ValueError, match="passes is a count"):
        make_strategy("bald", np.random.default_rng(0), 0.9, {"passes": 1})
    assert {"entropy", "random", "dagger", "margin", "gated", "ensemble", "bald"} <= set(STRATEGIES)


class EveryKth(Strategy):
    """A stranger's strategy: every K-th frame of each round, the teacher acting (K a parameter)."""

    name, source = "every_kth", "every_kth"
    parameters: ClassVar[dict[str, float]] = {"k": 3}

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        super().__init__(rng, beta, **params)
        self.frame: dict[int, int] = {}

    def round_started(self, agent: int) -> None:
        self.frame[agent] = 0

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        self.frame[agent] += 1
        return self.frame[agent] % int(self.params["k"]) == 0


def test_a_strangers_strategy_registers_and_its_interventions_are_runs(simulator: str, tmp_path: Path) -> None:
    register_strategy(EveryKth)
    try:
        _, result, samples = play(simulator, tmp_path, "every_kth", budget=12, params={"k": 2})
        # every other frame of each agent's round: no two queried frames in a row, each one an intervention
        assert result["queried"] == len(samples) == 12 == result["interventions"]
        assert set(samples.source) == {"every_kth"}
        with pytest.raises(ValueError, match="is taken"):
            register_strategy(type("Other", (EveryKth,), {}))
    finally:
        STRATEGIES.pop("every_kth")


def test_the_docs_example_strategy_registers_and_decides(tmp_path: Path) -> None:
    page = (Path(__file__).resolve().parents[1] / "docs" / "strategies.md").read_text()
    code = page.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "docs/strategies.md", "exec"), {})  # the page's own example
    try:
        rule = make_strategy("low_confidence", np.random.default_rng(0), 0.9, {"floor": 0.6})
        assert rule.query(0, {"action": "forward", "probs": {"forward": 0.55, "turn_left": 0.45}})
        assert not rule.query(0, {"action": "forward", "probs": {"forward": 0.65, "turn_left": 0.35}})
    finally:
        STRATEGIES.pop("low_confidence")
