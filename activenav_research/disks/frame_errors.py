"""A recurrent model's errors on its held-out rounds, frame by frame, by where its teacher's target is.

    python -m activenav_research.disks.frame_errors MODEL [MODEL ...]

For each MODEL (a recurrent model trained on data collected with `--goal`), takes the validation rounds its
training held out (its metadata's data sets, seed and `val_split`: the same rounds), plays each from a zero
state as training's validation does (its codes from `--code-cache`'s copy where the training kept one), and
prints each phase's share of the frames, the share the model's argmax gets wrong, and the teacher>network
action counts. The phases: searching; in view on the left (L) or right (R) of the heading, by how far off it
(<3°: the teacher goes forward; 3° or more: it turns); out of view for 1-10, 11-50, 51+ frames. Models trained
on the same data and seed are scored on the same frames.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import torch

from activenav_research.disks.sides import off_band, unseen_band
from prediction_server.modelfile import load_model
from prediction_server.networks import feeds_argmax, mean_policy
from prediction_server.preprocess import resolve_precision
from prediction_server.train_recurrent import encode_rounds, padded, split_rounds


def phase(distance: float, bearing: float, unseen: float) -> str:
    """The phase of one frame's `goal` row (distance, bearing, frames unseen)."""
    if math.isnan(distance):
        return "searching"
    if unseen > 0:
        return "out of view " + unseen_band(unseen)
    return f"in view {'L' if bearing > 0 else 'R'} {off_band(bearing)}"


def confusions(path: str) -> tuple[dict[str, np.ndarray], tuple[str, ...]]:
    """Each phase's (teacher, network) action counts over MODEL's validation rounds, and its action names."""
    module, spec, _ = load_model(path)
    cfg = spec.training["config"]
    device = torch.device("cpu")
    precision = resolve_precision(cfg.get("precision", "auto"), device.type)
    rounds = encode_rounds(cfg["data"], module, spec, precision, device, cfg.get("code_cache"), True,
                           feeds_argmax(module))  # fmt: skip
    _, val = split_rounds(len(rounds.codes), cfg["val_split"], np.random.default_rng(cfg["seed"]))
    held = rounds.take(val)
    assert held.goals is not None
    n = len(spec.action_names)
    counts: dict[str, np.ndarray] = {}
    module.eval()
    with torch.inference_mode():
        for start in range(0, len(held.codes), 32):
            index = np.arange(start, min(start + 32, len(held.codes)))
            x, _, performed, _ = padded(held, index)
            logits, _, _ = module.member_outputs(x, actions=performed)
            said = mean_policy(logits).argmax(-1).numpy()
            for row, i in enumerate(index):
                frames = zip(held.goals[i], held.labels[i], said[row, : len(held.labels[i])], strict=True)
                for (distance, bearing, unseen), label, answer in frames:
                    if label >= 0:
                        counts.setdefault(phase(distance, bearing, unseen), np.zeros((n, n), int))[label, answer] += 1
    return counts, spec.action_names


def main(paths: list[str]) -> None:
    """Print each model's table, then every model's error by phase side by side."""
    tables = {}
    for path in paths:
        counts, names = confusions(path)
        tables[path] = counts
        total = sum(int(c.sum()) for c in counts.values())
        print(f"\n{path}: {total} frames; teacher>network counts, rows and columns {list(names)}")
        for key in sorted(counts):
            c = counts[key]
            print(f"  {key:18s} {c.sum():6d} {c.sum() / total:6.1%} wrong {1 - np.trace(c) / c.sum():6.1%}  "
                  f"{c.tolist()}")  # fmt: skip
        every = sum(counts.values())
        print(f"  {'all':18s} {every.sum():6d} {'':6s} wrong {1 - np.trace(every) / every.sum():6.1%}")
    if len(paths) > 1:
        print("\nwrong, by phase: " + " | ".join(paths))
        for key in sorted(set().union(*tables.values())):
            cells = [(1 - np.trace(t[key]) / t[key].sum()) if key in t else float("nan") for t in tables.values()]
            print(f"  {key:18s} " + " ".join(f"{c:7.1%}" for c in cells))


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
