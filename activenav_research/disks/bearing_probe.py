"""Does a recurrent model's frozen encoder see how far off the heading a disk in view is? A probe.

    python -m activenav_research.disks.bearing_probe MODEL

Takes the rounds MODEL trained on (its metadata's data sets, recorded with `--goal`; codes from its
`--code-cache`), keeps the frames where the teacher heads for a target in view less than 20° off, and bins
them by side and band: right / left of the heading, 10-20°, 3-10°, <3° (the teacher turns at 3° or more).
Fits a linear probe and a one-hidden-layer probe (256 units) on the codes of the training rounds, each band
weighted by the inverse of its frames (so a rare band counts as much as a common one), 30 epochs of Adam,
seed 0, and prints each band's recall on the validation rounds the training held out, with the confusion
matrix (rows: true band). The frames' own codes only, no memory: what one frame shows the policy.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import nn

from activenav_research.disks.sides import OFF_EDGES_DEG, off_band
from prediction_server.modelfile import load_model
from prediction_server.preprocess import resolve_precision
from prediction_server.train_recurrent import Rounds, encode_rounds, split_rounds

# `off_band`'s bands under its last limit, right of the heading (outermost first), then left (innermost first)
_INNER = [off_band(np.radians(low)) for low in (0, *OFF_EDGES_DEG[:-1])]
BANDS = tuple([f"R {b}" for b in reversed(_INNER)] + [f"L {b}" for b in _INNER])


def band_index(degrees: np.ndarray) -> np.ndarray:
    """The `BANDS` index of each bearing (degrees, positive: on the left, as `sides.where`; under the last limit)."""
    band = np.searchsorted(OFF_EDGES_DEG, np.abs(degrees), side="right")  # 0: the innermost
    return np.where(degrees > 0, len(_INNER) + band, len(_INNER) - 1 - band)


def banded(rounds: Rounds, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The codes (N, code) float32 and bands (N,) of `index`'s frames with a target in view under 20° off."""
    codes, bands = [], []
    assert rounds.goals is not None
    for i in index:
        distance, bearing, unseen = rounds.goals[i].T
        degrees = np.degrees(bearing)
        keep = ~np.isnan(distance) & (unseen == 0) & (np.abs(degrees) < OFF_EDGES_DEG[-1])
        codes.append(np.asarray(rounds.codes[i][keep], np.float32))
        bands.append(band_index(degrees[keep]))
    return torch.from_numpy(np.concatenate(codes)), torch.from_numpy(np.concatenate(bands))


def probe(x: torch.Tensor, y: torch.Tensor, hidden: int, seed: int = 0, n: int = len(BANDS)) -> nn.Module:
    """A classifier of `n` classes (`BANDS`' by default; `hidden` 0: linear) fitted to codes `x` and classes `y`,
    classes weighted evenly."""
    torch.manual_seed(seed)
    net: nn.Module = nn.Linear(x.shape[1], n) if hidden == 0 else nn.Sequential(
        nn.Linear(x.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, n))  # fmt: skip
    weight = 1.0 / torch.bincount(y, minlength=n).clamp(min=1).float()
    weight *= n / weight.sum()
    optimizer = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(30):
        for batch in torch.randperm(len(x)).split(512):
            loss = nn.functional.cross_entropy(net(x[batch]), y[batch], weight=weight)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return net


def confusions(
    xt: torch.Tensor, yt: torch.Tensor, xv: torch.Tensor, yv: torch.Tensor, n: int
) -> Iterator[tuple[int, np.ndarray]]:
    """Standardise `xt` and `xv` in place by `xt`'s mean and spread, then for a linear probe and one of 256
    hidden units (`probe`, `n` classes, fitted to `xt`, `yt`) yield the hidden units (0: linear) and its
    confusion matrix on `xv`, `yv` (n × n ints; rows: the true class)."""
    mean, std = xt.mean(0), xt.std(0) + 1e-3
    xt.sub_(mean).div_(std)
    xv.sub_(mean).div_(std)
    for hidden in (0, 256):
        net = probe(xt, yt, hidden, n=n)
        with torch.no_grad():
            said = torch.cat([net(b).argmax(1) for b in xv.split(4096)])
        matrix = np.zeros((n, n), int)
        np.add.at(matrix, (yv.numpy(), said.numpy()), 1)
        yield hidden, matrix


def recalls(matrix: np.ndarray, names: Sequence[str], form: str = ".0%") -> str:
    """Each class's recall in `matrix` (`confusions`'), as "NAME 85%, …" (`form`: the percentages' format)."""
    return ", ".join(f"{c} {matrix[i, i] / max(matrix[i].sum(), 1):{form}}" for i, c in enumerate(names))


def main(path: str) -> None:
    """Print the band counts, then each probe's recall and confusions on the held-out rounds."""
    module, spec, _ = load_model(path)
    cfg = spec.training["config"]
    precision = resolve_precision(cfg.get("precision", "auto"), "cpu")
    rounds = encode_rounds(cfg["data"], module, spec, precision, torch.device("cpu"), cfg.get("code_cache"), True)
    train, val = split_rounds(len(rounds.codes), cfg["val_split"], np.random.default_rng(cfg["seed"]))
    (xt, yt), (xv, yv) = banded(rounds, train), banded(rounds, val)
    n = len(BANDS)
    print(f"frames by band {list(BANDS)}: training {np.bincount(yt, minlength=n).tolist()}, "
          f"validation {np.bincount(yv, minlength=n).tolist()}")  # fmt: skip
    for hidden, matrix in confusions(xt, yt, xv, yv, n):
        print(f"\n{'linear' if hidden == 0 else f'{hidden} hidden units'}: recall {recalls(matrix, BANDS)}")
        print(matrix)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
