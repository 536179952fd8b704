"""The optimizer and learning-rate schedule of a training run, from its settings."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch

from prediction_server.config import TrainConfig


def make_optimizer(cfg: TrainConfig, params: Iterable[torch.nn.Parameter],
                   steps: int) -> tuple[torch.optim.Optimizer, Any]:  # fmt: skip
    """`cfg.optimizer` (adam or sgd) over `params`, and `cfg.schedule` (cosine to 0 over `steps` steps, or
    constant); a `ValueError` names an unknown one."""
    if cfg.optimizer == "sgd":
        optimizer: torch.optim.Optimizer = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum)
    elif cfg.optimizer == "adam":
        optimizer = torch.optim.Adam(params, lr=cfg.lr)
    else:
        raise ValueError(f"optimizer {cfg.optimizer!r} is not sgd or adam")
    if cfg.schedule == "cosine":
        return optimizer, torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps)
    if cfg.schedule == "constant":
        return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambda _: 1.0)
    raise ValueError(f"schedule {cfg.schedule!r} is not cosine or constant")
