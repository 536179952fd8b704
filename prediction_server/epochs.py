"""What both trainers (`train` for frame networks, `train_recurrent` for recurrent ones) record of an epoch, and
how they save the best model so far with its summary."""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import Any

from torch import nn

from prediction_server.config import TrainConfig
from prediction_server.modelfile import ModelSpec, save_model
from protocol.cli import command_line


def epoch_row(epoch: int, loss: float, val_error: float | None, test_error: float | None, seen: float,
              seconds: float) -> dict[str, Any]:  # fmt: skip
    """One epoch's line: training loss, validation and test error (None where not measured, NaN included),
    samples a second."""

    def rounded(value: float | None) -> float | None:
        return None if value is None or math.isnan(value) else round(value, 5)

    return {"epoch": epoch, "train_loss": round(loss, 5), "val_error": rounded(val_error),
            "test_error": rounded(test_error), "samples_per_s": round(seen / seconds, 1)}  # fmt: skip


def save_best(cfg: TrainConfig, module: nn.Module, spec: ModelSpec, fields: dict[str, Any], row: dict[str, Any],
              history: list[dict[str, Any]]) -> dict[str, Any]:  # fmt: skip
    """Save `module` as the best model so far (the epoch of `row`) to `cfg.out`, atomically, its training
    metadata the summary returned: the command and settings, the run's own `fields` (samples, processes,
    init, ...), the best epoch's errors, the history so far, and the file's version."""
    summary = {
        "command": command_line(),
        "config": asdict(cfg),
        "data": cfg.data,
        "test_data": cfg.test,
        **fields,
        "epochs": row["epoch"],
        "best_epoch": row["epoch"],
        "val_error": row["val_error"],
        "test_error": row["test_error"],
        "history": history,
    }
    spec.training = summary
    summary["version"] = save_model(cfg.out, module, spec, cfg.weights_dtype)
    return summary
