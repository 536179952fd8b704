"""Query strategies of `agent-client active`: which visited frames the teacher labels, and who acts on them.

A strategy is a class registered by name (`register_strategy`); `active` makes one per iteration and asks
it, frame by frame and agent by agent, whether to query. The contract a plug-in meets (docs/strategies.md):

- `name`, and `source`: what the data set records as its queried frames' `source`;
- `teacher_acts`: a queried frame is performed with the teacher's action (the paper's), or with the
  network's (DAgger: the network keeps control, the teacher labels);
- `recurrent`: whether it suits a recurrent model, which trains on whole rounds (only strategies that label
  every frame of the rounds they play do);
- `parameters`: its knobs and their defaults, set with `active --param NAME=VALUE` (the paper's `--beta`
  is entropy's and random's);
- `query(agent, prediction) -> bool`, called once per visited frame in visiting order, with the network's
  answer for that frame (`action`, `probs` by action name, `entropy`, and `scores` by name where it asks for
  them); `round_started(agent)` before the first frame of each round an agent plays;
- `request()`: the opt-in fields of its `predict_batch` requests, e.g. `{"scores": ["bald"], "passes": 16}`:
  uncertainty the prediction server computes with several forward passes (PROTOCOL.md); none by default.

It may keep state across calls; its random draws come from `self.rng`, seeded by the run seed and the
iteration.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np

from protocol.plugins import register_class


class Strategy:
    """The base of every strategy: query nothing. Subclass, set the class attributes, override `query`."""

    name: ClassVar[str] = ""
    source: ClassVar[str] = ""
    teacher_acts: ClassVar[bool] = True
    recurrent: ClassVar[bool] = False
    parameters: ClassVar[dict[str, float]] = {}
    summary: ClassVar[str] = ""  # the one formula it computes, for `--help` and the docs

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        unknown = sorted(set(params) - set(self.parameters))
        if unknown:
            known = ", ".join(self.parameters) or "none"
            raise ValueError(f"strategy {self.name} has no parameter {unknown[0]!r} (its parameters: {known})")
        self.rng = rng
        self.beta = beta
        self.params = {**self.parameters, **{k: float(v) for k, v in params.items()}}

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        """Whether the teacher labels this frame of `agent`'s round."""
        return False

    def request(self) -> dict[str, Any]:
        """The opt-in fields of the `predict_batch` requests whose answers `query` reads."""
        return {}

    def round_started(self, agent: int) -> None:
        """`agent` starts a new round."""


STRATEGIES: dict[str, type[Strategy]] = {}
"""Every registered strategy by name: `active --strategy NAME` offers exactly these."""


def register_strategy(cls: type[Strategy]) -> type[Strategy]:
    """List `cls` under its `name` (usable as a class decorator); another class under a taken name is an error."""
    register_class(STRATEGIES, cls, "strategy", "name", "source")
    return cls


def make_strategy(name: str, rng: np.random.Generator, beta: float, params: dict[str, float] | None = None) -> Strategy:
    """The registered strategy `name` with its `params`; an unknown name or parameter is a `ValueError`."""
    cls = STRATEGIES.get(name)
    if cls is None:
        raise ValueError(f"strategy {name!r} is not one of {sorted(STRATEGIES)}")
    return cls(rng, beta, **(params or {}))


@register_strategy
class Entropy(Strategy):
    """Hussein et al.'s rule: query where the network is unsure."""

    name, source = "entropy", "active"
    summary = "H(p) = -sum_a p_a ln p_a > beta"

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        return prediction["entropy"] > self.beta


@register_strategy
class Random(Strategy):
    """The paper's baseline: query at random, as often as entropy would have so far in this iteration."""

    name, source = "random", "random"
    summary = "u < (frames so far with H > beta) / (frames so far), u ~ U(0, 1)"

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        super().__init__(rng, beta, **params)
        self.visited = self.above = 0

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        self.visited += 1
        self.above += prediction["entropy"] > self.beta
        return bool(self.rng.random() < self.above / self.visited)


@register_strategy
class DAgger(Strategy):
    """Ross et al. 2011: the network keeps control, the teacher labels every frame it visits."""

    name, source = "dagger", "dagger"
    teacher_acts, recurrent = False, True
    summary = "every frame"

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        return True


def margin(prediction: dict[str, Any]) -> float:
    """The gap between the answer's two likeliest actions, p_(1) - p_(2)."""
    top = sorted(prediction["probs"].values(), reverse=True)
    return top[0] - top[1]


@register_strategy
class Margin(Strategy):
    """Scheffer et al. 2001: query where the two likeliest actions are close."""

    name, source = "margin", "margin"
    parameters: ClassVar[dict[str, float]] = {"margin": 0.2}
    summary = "p_(1) - p_(2) < margin (the top two probabilities)"

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        return margin(prediction) < self.params["margin"]


@register_strategy
class Gated(Strategy):
    """Gated interactive imitation in the way of EnsembleDAgger and ThriftyDAgger (Menda et al. 2019, Hoque et
    al. 2021), on the network's entropy: the teacher takes over when the network grows unsure, drives (every
    frame labelled) until the network, looking at the teacher's states, is sure again, and hands back."""

    name, source = "gated", "gated"
    parameters: ClassVar[dict[str, float]] = {"close": 0.5, "min_frames": 5}
    summary = "take over when H > beta; hand back when H < close, after at least min_frames frames"

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        super().__init__(rng, beta, **params)
        if self.params["close"] > beta:
            raise ValueError(f"gated's close ({self.params['close']:g}) must be at most beta ({beta:g})")
        self.driving: dict[int, int] = {}  # agents the teacher drives: frames it has driven

    def round_started(self, agent: int) -> None:
        self.driving.pop(agent, None)

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        entropy = prediction["entropy"]
        if agent not in self.driving:
            if entropy <= self.beta:
                return False
            self.driving[agent] = 0
        self.driving[agent] += 1
        if self.driving[agent] >= self.params["min_frames"] and entropy < self.params["close"]:
            del self.driving[agent]  # handed back: this frame is the teacher's last
        return True


@register_strategy
class Ensemble(Strategy):
    """Query by committee (Seung et al. 1992) with the committee's KL to its consensus (McCallum and Nigam
    1998), the members being K heads on one encoder, each trained on its own bootstrap half of the data (a
    model trained with the recipe field `heads`): query where the members disagree."""

    name, source = "ensemble", "ensemble"
    parameters: ClassVar[dict[str, float]] = {"threshold": 0.02}
    summary = "H(mean_k p_k) - mean_k H(p_k) > threshold, over the K heads"

    def request(self) -> dict[str, Any]:
        return {"scores": ["disagreement"]}

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        return prediction["scores"]["disagreement"] > self.params["threshold"]


@register_strategy
class Bald(Strategy):
    """BALD (Houlsby et al. 2011) with MC dropout (Gal, Islam and Ghahramani 2017): query where T dropout masks'
    answers disagree, the information a label would give about the weights (a model trained with the recipe
    field `dropout`)."""

    name, source = "bald", "bald"
    parameters: ClassVar[dict[str, float]] = {"threshold": 0.005, "passes": 16}
    summary = "H(mean_t p_t) - mean_t H(p_t) > threshold, over T = passes dropout masks"

    def __init__(self, rng: np.random.Generator, beta: float, **params: float) -> None:
        super().__init__(rng, beta, **params)
        if int(self.params["passes"]) != self.params["passes"] or not 2 <= self.params["passes"] <= 256:
            raise ValueError(f"bald's passes is a count of dropout masks, 2 to 256, got {self.params['passes']:g}")

    def request(self) -> dict[str, Any]:
        return {"scores": ["bald"], "passes": int(self.params["passes"])}

    def query(self, agent: int, prediction: dict[str, Any]) -> bool:
        return prediction["scores"]["bald"] > self.params["threshold"]
