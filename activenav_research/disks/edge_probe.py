"""Does a disk at the frame's edge reach the frozen encoder's code, or only its convolutions? A probe.

    python -m activenav_research.disks.edge_probe MODEL DATA [CACHE]

MODEL is a recurrent model on a frozen encoder (its `features.*` and fc layer `head.1.*`); DATA a data set
recorded with `--goal` (the teacher's target at every frame). Each frame gets a class: the teacher's target in
view (never out of view) 20° or more off to the right, under 20° to the right, under 20° to the left, 20° or
more to the left, or no target in view (searching, or heading for one out of view). The rounds are split
80 / 20 by a seeded permutation (seed 0); a linear probe and a one-hidden-layer probe (256 units; classes
weighted evenly, 30 epochs of Adam, `bearing_probe.confusions`) are fitted on the training rounds' frames and scored
on the others', twice: on the code the memory reads (500 numbers: the encoder's fc layer + ReLU) and on the
convolutions' output it is made from (70 × 8 × 11, what `rgb_gru_fc` reads). If the convolutions tell the
edge and the code does not, the fc layer drops it; if neither, the convolutions do not see it. CACHE (optional)
keeps the codes of both between runs (`encode_rounds`' cache).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from activenav_research.disks.bearing_probe import confusions, recalls
from prediction_server.modelfile import load_model
from prediction_server.networks import build_network
from prediction_server.preprocess import resolve_precision
from prediction_server.train_recurrent import Rounds, encode_rounds

EDGE_DEG = 20.0
CLASSES = ("none in view", "R 20°+", "R <20°", "L <20°", "L 20°+")


def classes(rounds: Rounds, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The codes (N, code) float32 and `CLASSES` index (N,) of every frame of the rounds at `index`."""
    codes, labels = [], []
    assert rounds.goals is not None
    for i in index:
        distance, bearing, unseen = rounds.goals[i].T
        degrees = np.degrees(bearing)  # positive: on the left
        in_view = ~np.isnan(distance) & (unseen == 0)
        label = np.where(degrees > 0, np.where(degrees >= EDGE_DEG, 4, 3), np.where(degrees <= -EDGE_DEG, 1, 2))
        labels.append(np.where(in_view, label, 0))
        codes.append(np.asarray(rounds.codes[i], np.float32))
    return torch.from_numpy(np.concatenate(codes)), torch.from_numpy(np.concatenate(labels))


def report(name: str, rounds: Rounds) -> None:
    """Fit both probes on `rounds`' training rounds and print their recall by class on the others."""
    order = np.random.default_rng(0).permutation(len(rounds.codes))
    cut = int(0.8 * len(order))
    (xt, yt), (xv, yv) = classes(rounds, order[:cut]), classes(rounds, order[cut:])
    n = len(CLASSES)
    print(f"\n{name} ({xt.shape[1]} numbers a frame): frames by class {list(CLASSES)}: training "
          f"{np.bincount(yt, minlength=n).tolist()}, held out {np.bincount(yv, minlength=n).tolist()}")  # fmt: skip
    for hidden, matrix in confusions(xt, yt, xv, yv, n):
        recall = recalls(matrix, CLASSES, ".1%")
        print(f"  {'linear' if hidden == 0 else f'{hidden} hidden units'}: recall {recall}")
        print("  " + str(matrix).replace("\n", "\n  "))


def main(path: str, data: str, cache: str | None) -> None:
    """Encode `data` through MODEL's encoder both ways and print both probes' tables."""
    module, spec, _ = load_model(path)
    precision = resolve_precision(spec.training["config"].get("precision", "auto"), "cpu")
    cpu = torch.device("cpu")
    report("the code", encode_rounds([data], module, spec, precision, cpu, cache, goals=True))
    convolutions = build_network("rgb_gru_fc")
    own = convolutions.state_dict()
    theirs = {k: v for k, v in module.state_dict().items() if k in own and k.startswith("features.")}
    convolutions.load_state_dict(theirs, strict=False)
    del module
    report("the convolutions", encode_rounds([data], convolutions, spec, precision, cpu, cache, goals=True))


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], sys.argv[3] if len(sys.argv) == 4 else None)
