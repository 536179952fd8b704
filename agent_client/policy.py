"""How an agent turns the network's output into an action: its argmax (the paper's), or a draw from it.

The network is trained to give the teacher's action distribution for a frame. Where the frame does not
decide the teacher's action (a search: the teacher turns a full turn, then walks somewhere it chose out of
view), the argmax always picks the commonest label, and an agent that turns whenever nothing is in view
turns for ever; a draw keeps the mix of turning and walking that the teacher showed in such frames.

A sampling policy is reproducible: the draws of a round come from a generator seeded by the round's seed
alone (`Policy.rng(seed)`), one uniform number per frame, so a round's actions do not depend on which slot,
vector or batch played it, and a round cut short by a lower time limit is a prefix of the full one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

POLICY_KINDS = ("argmax", "sample")
_STREAM = 0x9E3779B1  # keeps the policy's draws apart from every other use of a round's seed


@dataclass(frozen=True)
class Policy:
    """`argmax`, or `sample` from the probabilities raised to 1/`temperature` and renormalised."""

    kind: str = "argmax"
    temperature: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in POLICY_KINDS:
            raise ValueError(f"policy {self.kind!r} is not one of {POLICY_KINDS}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ValueError(f"a policy's temperature must be a positive number, got {self.temperature}")
        if self.kind == "argmax" and self.temperature != 1.0:
            raise ValueError("the argmax policy takes no temperature")

    @classmethod
    def parse(cls, text: str) -> Policy:
        """`argmax`, `sample` or `sample:T` (T the temperature), as `str(policy)` writes them."""
        kind, _, temperature = text.partition(":")
        if not temperature:
            return cls(kind)
        try:
            value = float(temperature)
        except ValueError:
            raise ValueError(f"policy {text!r}: the temperature {temperature!r} is not a number") from None
        return cls(kind, value)

    def __str__(self) -> str:
        return self.kind if self.kind == "argmax" or self.temperature == 1.0 else f"{self.kind}:{self.temperature:g}"

    @property
    def deterministic(self) -> bool:
        """Whether the action follows from the frame alone."""
        return self.kind == "argmax"

    def rng(self, seed: int) -> np.random.Generator | None:
        """The generator of a round's draws (None for argmax)."""
        return None if self.deterministic else np.random.default_rng([_STREAM, seed])

    def act(self, result: dict, rng: np.random.Generator | None) -> str:
        """The action for one prediction result (`{"action", "probs": {name: p}}`, as the predictor replies).

        Sampling reads the actions in name order, so the draw does not depend on the order of the reply's map.
        """
        if rng is None:
            return result["action"]
        names = sorted(result["probs"])
        p = np.array([result["probs"][n] for n in names], dtype=np.float64)
        if self.temperature != 1.0:
            p = np.power(np.clip(p, 0.0, None), 1.0 / self.temperature)
        cumulative = np.cumsum(p)
        u = rng.random() * cumulative[-1]  # drawn even when unused below: one number per frame, always
        if not (math.isfinite(cumulative[-1]) and cumulative[-1] > 0):
            return result["action"]
        return names[min(int(np.searchsorted(cumulative, u, side="right")), len(names) - 1)]


ARGMAX = Policy()
