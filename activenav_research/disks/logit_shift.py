"""A recurrent model with its policy's logits shifted: a decision rule moved, the network unchanged.

    python -m activenav_research.disks.logit_shift MODEL OUT ACTION=SHIFT [ACTION=SHIFT ...]

Writes OUT: MODEL with SHIFT added to the bias of every member's policy output for ACTION (for example
`forward=-1`: forward is taken only where its logit leads the others' by more than 1; its probability's odds
against each turn divided by e). The tracker's outputs, and so what it learnt, are as they were. The shift is
recorded in OUT's metadata (`training["logit_shift"]`, added to any shift MODEL had). A way to ask whether a
network that turns too late would do better if it turned sooner, everything it learnt held fixed.
"""

from __future__ import annotations

import sys

import torch

from prediction_server.modelfile import load_model, save_model
from prediction_server.networks import recurrent


def shift(model: str, out: str, shifts: dict[str, float]) -> str:
    """Write `out`, `model` with `shifts` (action name → logit shift) added; returns its version."""
    module, spec, _ = load_model(model)
    unknown = set(shifts) - set(spec.action_names)
    if unknown:
        raise SystemExit(f"{model} has no actions {sorted(unknown)}; its actions are {list(spec.action_names)}")
    if not recurrent(spec.network):
        raise SystemExit(f"{model} is a {spec.network}, not a recurrent network")
    delta = torch.tensor([shifts.get(name, 0.0) for name in spec.action_names])
    with torch.no_grad():
        for _, _, policy in module._members():
            policy.bias += delta.to(policy.bias.dtype)
    before = spec.training.get("logit_shift", {})
    spec.training["logit_shift"] = {n: before.get(n, 0.0) + shifts.get(n, 0.0) for n in spec.action_names}
    return save_model(out, module, spec)  # float32: the weights as loaded, exactly


if __name__ == "__main__":
    if len(sys.argv) < 4 or not all("=" in a for a in sys.argv[3:]):
        sys.exit(__doc__)
    pairs = dict(a.split("=", 1) for a in sys.argv[3:])
    print(shift(sys.argv[1], sys.argv[2], {k: float(v) for k, v in pairs.items()}))
