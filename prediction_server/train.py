"""Training: `prediction-server train --data DIR --network paper_cnn --out FILE [--init FILE]`.

Loads the data sets into memory, maps their action names onto the network's outputs (samples with an
action the network has no output for, i.e. `backward`, are dropped and counted), holds out whole
episodes for validation, and trains with a progress bar, printing train loss / validation error / test
error each epoch. The best model (lowest validation error) is saved atomically after each improvement, so
a killed run leaves the last good model or none, never half a file. The same seed gives the same model.
"""

from __future__ import annotations

__all__ = ["TrainConfig", "error_rate", "train"]

import json
import os
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from prediction_server.config import TrainConfig, recurrent_fields
from prediction_server.epochs import epoch_row, save_best
from prediction_server.modelfile import ModelSpec, load_model
from prediction_server.networks import DEFAULT_ACTIONS, NETWORKS, recurrent
from prediction_server.optim import make_optimizer
from prediction_server.preprocess import PREPROCESSING, precision_context, resolve_precision
from prediction_server.train_recurrent import MIRRORED, encoder_from, train_recurrent
from protocol.dataset import DatasetError, Samples, load_dataset, read_manifest, same_world


def labelled(dirs: list[str], action_names: tuple[str, ...]) -> tuple[Samples, np.ndarray, int]:
    """Samples of the data sets, their labels as indices into `action_names`, how many were dropped."""
    parts, labels, dropped = [], [], 0
    for directory in dirs:
        samples, manifest = load_dataset(directory)
        mapping = np.array([action_names.index(a) if a in action_names else -1 for a in manifest["action_names"]])
        y = mapping[samples.actions]
        keep = y >= 0
        dropped += int((~keep).sum())
        parts.append(samples.take(keep))
        labels.append(y[keep])
    return Samples.concatenate(parts), np.concatenate(labels), dropped


def error_rate(module: nn.Module, preprocess: Any, frames: np.ndarray, labels: np.ndarray, precision: str,
               batch: int = 256, device: torch.device | None = None) -> float:  # fmt: skip
    """Fraction of frames whose argmax differs from the label."""
    if len(labels) == 0:
        return float("nan")
    device = device or torch.device("cpu")
    module.eval()
    wrong = 0
    with torch.inference_mode(), precision_context(precision, device.type):
        for i in range(0, len(labels), batch):
            x = preprocess(frames[i : i + batch]).contiguous(memory_format=torch.channels_last).to(device)
            wrong += int((module(x).float().argmax(1).cpu().numpy() != labels[i : i + batch]).sum())
    return wrong / len(labels)


def _network(cfg: TrainConfig, input_shape: tuple[int, int]) -> tuple[nn.Module, ModelSpec, str | None, Any]:
    """The network to train: the `--init` model's (its weights, version and world), or a new one of
    `cfg.network` taking frames of `input_shape` (the data's)."""
    if cfg.memory is not None and cfg.memory < 1:
        raise ValueError(f"memory is a recurrent network's units, at least 1, got {cfg.memory}")
    hyper = {} if cfg.memory is None else {"memory": cfg.memory}
    if (cfg.heads is not None or cfg.dropout is not None) and (recurrent(cfg.network) or cfg.encoder_only):
        raise ValueError("heads and dropout shape a new frame network's head (not a recurrent one, nor encoder_only)")
    if recurrent(cfg.network):  # its encoder (or all of it) is read from --init by `train_recurrent`
        spec = ModelSpec(cfg.network, hyper, input_shape, DEFAULT_ACTIONS)  # type: ignore[arg-type]
        return spec.build(), spec, None, None
    if cfg.encoder_only:  # a new frame network on --init's encoder (a frame or recurrent model's), all trained
        if not cfg.init or not cfg.network:
            raise ValueError("encoder_only takes --init's encoder into a new --network: give both")
        if cfg.memory is not None:
            raise ValueError(f"memory is for a recurrent network; {cfg.network} has no memory")
        spec = ModelSpec(cfg.network, {}, input_shape, DEFAULT_ACTIONS)
        module = spec.build()
        version, world, _ = encoder_from(cfg.init, module, spec, encoder_only=True)
        return module, spec, version, world
    init = load_model(cfg.init) if cfg.init else None
    if init is not None and recurrent(init[1].network) and not cfg.network:  # going on: `train_recurrent`
        spec = ModelSpec(init[1].network, hyper, input_shape, DEFAULT_ACTIONS)
        return spec.build(), spec, None, None
    if cfg.memory is not None:
        named = cfg.network or (init[1].network if init else "paper_cnn")
        raise ValueError(f"memory is for a recurrent network; {named} has no memory")
    head = {k: v for k, v in (("heads", cfg.heads), ("dropout", cfg.dropout)) if v is not None}
    if init is not None and head:
        raise ValueError(f"{', '.join(head)} shape a new network; --init {cfg.init} keeps its own")
    if init is not None:
        module, spec, init_version = init
        if cfg.network and cfg.network != spec.network:
            raise ValueError(f"--init {cfg.init} is a {spec.network}, not the --network {cfg.network} asked for")
        if tuple(spec.input_shape) != tuple(input_shape):
            raise ValueError(f"data frames are {input_shape}, the --init network takes {spec.input_shape}")
        fresh = ModelSpec(spec.network, spec.hyperparameters, spec.input_shape, spec.action_names)
        return module, fresh, init_version, spec.world
    name = cfg.network or "paper_cnn"
    if name not in NETWORKS:
        raise ValueError(f"unknown network {name!r}; networks are {sorted(NETWORKS)}")
    unknown = sorted(set(head) - set(NETWORKS[name].defaults))
    if unknown:
        known = ", ".join(sorted(NETWORKS[name].defaults))
        raise ValueError(f"{name} has no hyperparameter {unknown[0]}; its hyperparameters: {known}")
    spec = ModelSpec(name, head, input_shape, DEFAULT_ACTIONS)
    return spec.build(), spec, None, None


def bootstrap(indices: torch.Tensor, heads: int, seed: int) -> torch.Tensor:
    """Which members learn from which samples (float (N, heads), each 0 or 1): about half of all samples each, a
    fixed draw per (sample, member, seed) from a hash of the three, so every epoch shows a member the same half
    (the bootstrap that keeps several heads on one encoder apart, Osband et al. 2016)."""
    members = torch.arange(1, heads + 1, dtype=torch.int64)
    mixed = (indices.to(torch.int64)[:, None] * 2654435761 + members * 40503 + seed * 2246822519) % (1 << 32)
    mixed = (mixed ^ (mixed >> 15)) * 2246822507 % (1 << 32)
    return ((mixed >> 13) & 1).float()


def member_loss(logits: torch.Tensor, y: torch.Tensor, indices: torch.Tensor, seed: int) -> torch.Tensor:
    """Cross-entropy of `logits`: (N, outputs), or every member's (N, heads, outputs), each member on its own
    bootstrap half of the samples (`bootstrap`)."""
    if logits.dim() == 2:
        return nn.functional.cross_entropy(logits.float(), y)
    n, heads, outputs = logits.shape
    losses = nn.functional.cross_entropy(logits.float().reshape(n * heads, outputs), y.repeat_interleave(heads),
                                         reduction="none").view(n, heads)  # fmt: skip
    weights = bootstrap(indices, heads, seed).to(losses.device)
    return (losses * weights).sum() / weights.sum().clamp(min=1.0)


def _split(samples: Samples, val_split: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation indices, holding out whole episodes (`val_split` of them)."""
    key = samples.seed * 1_000_003 + samples.episode
    episodes = np.unique(key)
    rng.shuffle(episodes)
    n_val = int(round(len(episodes) * val_split)) if val_split > 0 and len(episodes) > 1 else 0
    val_mask = np.isin(key, episodes[:n_val])
    return np.nonzero(~val_mask)[0], np.nonzero(val_mask)[0]


@dataclass(frozen=True)
class Dist:
    """Where this process trains: its rank among `world` processes (torchrun's environment; 0 of 1 alone) and
    its device."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        """The process that evaluates, prints and saves."""
        return self.rank == 0


def _dist(cfg: TrainConfig) -> Dist:
    """This process's place: alone, or one rank of a `torchrun` group (its process group started here: gloo
    on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise ValueError(f"device {cfg.device!r} is not auto, cpu or cuda")
    cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    if cuda and not torch.cuda.is_available():
        raise ValueError("--device cuda, but torch sees no CUDA device")
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    return Dist(rank, world, device)


def _epoch(cfg: TrainConfig, epoch: int, module: nn.Module, preprocess: Any, frames: torch.Tensor,
           labels: torch.Tensor, order: np.ndarray, optimizer: torch.optim.Optimizer, scheduler: Any,
           dist: Dist | None = None, flips: torch.Tensor | None = None,
           mirrored: torch.Tensor | None = None) -> tuple[float, int, float]:  # fmt: skip
    """One pass over `order` in global batches of `cfg.batch_size`, each split over the ranks (every rank
    holds the same `order`; the gradients are averaged by DDP, so a step is the step one process would take on
    the whole batch). A last batch smaller than the number of ranks is left out. With `flips` (bool, one per
    sample, as `labels`) the samples it marks are learnt mirrored left to right: the frame flipped, the label mapped by
    `mirrored` (label → label, the turns swapped). Mean training loss over every rank's samples, samples seen by
    all ranks, seconds."""
    dist = dist or Dist()
    module.train()
    total, seen = 0.0, 0
    started = time.perf_counter()
    starts = [i for i in range(0, len(order), cfg.batch_size) if len(order[i : i + cfg.batch_size]) >= dist.world]
    bar = tqdm(starts, desc=f"epoch {epoch}/{cfg.epochs}", unit="batch", leave=False,
               disable=cfg.quiet or not dist.main)  # fmt: skip
    for i in bar:
        batch = order[i : i + cfg.batch_size]
        idx = torch.from_numpy(np.array_split(batch, dist.world)[dist.rank])
        x, y = preprocess(frames[idx]), labels[idx]
        if flips is not None and mirrored is not None:
            flip = flips[idx]
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            y = torch.where(flip, mirrored[y], y)
        x = x.contiguous(memory_format=torch.channels_last).to(dist.device)
        with precision_context(cfg.precision, dist.device.type):
            logits = module(x)
        loss = member_loss(logits, y.to(dist.device), idx, cfg.seed)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        total += float(loss.detach()) * len(idx)
        seen += len(batch)
        bar.set_postfix(loss=f"{total * dist.world / seen:.4f}")
    if dist.world > 1:  # every rank's loss sum, for the epoch's mean
        summed = torch.tensor([total], dtype=torch.float64, device=dist.device)
        torch.distributed.all_reduce(summed)
        total = float(summed.item())
    return total / max(seen, 1), seen, time.perf_counter() - started


def _board(directory: str | None) -> Any:
    """A `torch.utils.tensorboard.SummaryWriter` on `directory`, or None without one; a `ValueError` when the
    `tensorboard` package is missing."""
    if not directory:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ValueError("--tensorboard needs the tensorboard package: pip install 'activenav[tensorboard]'") from None
    return SummaryWriter(directory)


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run training; returns the summary written into the model file's `training` metadata.

    Steps: read the data sets (one world; frames of one shape, from their manifests), build or load the
    network, hold out whole episodes for validation, then train epoch by epoch, saving the best epoch by
    validation error (training loss without a validation set) atomically as soon as it is reached.
    Under `torchrun` every rank reads the same data and takes its share of each batch (DDP averages the
    gradients); rank 0 alone evaluates, prints, writes TensorBoard events and saves, and only it returns the
    summary (the others return `{"rank": r}`).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    dist = _dist(cfg)
    cfg = replace(cfg, precision=resolve_precision(cfg.precision, dist.device.type))  # recorded as it ran
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    manifests = [(d, read_manifest(d)) for d in [*cfg.data, *(cfg.test or [])]]
    world = same_world(manifests)
    shapes = {tuple(m["frame_shape"][:2]) for _, m in manifests}
    if len(shapes) != 1:
        raise DatasetError(f"the data sets hold frames of different shapes {sorted(shapes)}")
    module, spec, init_version, init_world = _network(cfg, shapes.pop())
    if cfg.init and init_world is not None and init_world != world:
        raise DatasetError(f"--init {cfg.init} was trained on world {init_world}; the data is world {world}")
    spec.world = world
    if recurrent(spec.network):
        return train_recurrent(cfg, module, spec, dist.device, dist.world)
    memory_only = [
        name for name in recurrent_fields() if getattr(cfg, name) != TrainConfig.__dataclass_fields__[name].default
    ]
    if memory_only:
        raise ValueError(f"{', '.join(memory_only)}: recipe fields only the recurrent trainer reads; "
                         f"{spec.network} has no memory")  # fmt: skip
    module = module.to(dist.device, memory_format=torch.channels_last)
    trained: nn.Module = module
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        trained = DistributedDataParallel(
            module, device_ids=[dist.device.index] if dist.device.type == "cuda" else None
        )
    preprocess = PREPROCESSING[spec.preprocessing]
    samples, labels, dropped = labelled(cfg.data, spec.action_names)
    train_idx, val_idx = _split(samples, cfg.val_split, rng)
    val_frames, val_labels = samples.frames[val_idx], labels[val_idx]
    test_frames = test_labels = None
    if cfg.test:
        test, test_labels, _ = labelled(cfg.test, spec.action_names)
        test_frames = test.frames
    steps_per_epoch = max(1, sum(1 for i in range(0, len(train_idx), cfg.batch_size)
                                 if len(train_idx) - i >= dist.world))  # fmt: skip
    optimizer, scheduler = make_optimizer(cfg, module.parameters(), cfg.epochs * steps_per_epoch)
    frames_t = torch.from_numpy(samples.frames)
    labels_t = torch.from_numpy(labels.astype(np.int64))
    flips = mirrored = heading = None
    if cfg.mirror:  # the frames it may mirror: never the teacher's search (a left spin), where the data records it
        heading = np.ones(len(labels), bool) if samples.goal is None else ~np.isnan(samples.goal[:, 0])
        names = spec.action_names
        mirrored = torch.tensor([names.index(b) if (b := MIRRORED.get(a, a)) in names else k
                                 for k, a in enumerate(names)])  # fmt: skip
    history, best, best_epoch = [], float("inf"), -1
    summary: dict[str, Any] = {}
    board = _board(cfg.tensorboard) if dist.main else None
    for epoch in range(1, cfg.epochs + 1):
        order = train_idx[rng.permutation(len(train_idx))]  # the same on every rank: the same seed
        if heading is not None:  # half of each epoch's samples mirrored (the same draws on every rank)
            flips = torch.zeros(len(labels), dtype=torch.bool)
            flips[order] = torch.from_numpy((rng.random(len(order)) < 0.5) & heading[order])
        loss, seen, seconds = _epoch(cfg, epoch, trained, preprocess, frames_t, labels_t, order, optimizer, scheduler,
                                     dist, flips, mirrored)  # fmt: skip
        if not dist.main:
            continue  # rank 0 evaluates and saves; the next epoch's first all-reduce waits for it
        val_error = error_rate(module, preprocess, val_frames, val_labels, cfg.precision, device=dist.device)
        test_error = (
            error_rate(module, preprocess, test_frames, test_labels, cfg.precision, device=dist.device)
            if test_frames is not None
            else None
        )
        row = epoch_row(epoch, loss, val_error, test_error, seen, seconds)
        history.append(row)
        if board is not None:
            _log_epoch(board, epoch * steps_per_epoch, row, scheduler.get_last_lr()[0])
        score = val_error if not np.isnan(val_error) else loss
        if score <= best:
            best, best_epoch = score, epoch
            fields = {"samples": int(len(train_idx)), "processes": dist.world, "val_samples": int(len(val_idx)),
                      "dropped_samples": dropped,
                      "init": {"path": cfg.init, "version": init_version,
                               "taken": "encoder" if cfg.encoder_only else "all"} if cfg.init else None,
                      "mirror": cfg.mirror}  # fmt: skip
            summary = save_best(cfg, module, spec, fields, row, history)
        row["saved"] = best_epoch == epoch
        if not cfg.quiet:
            print(json.dumps(row), flush=True)  # after the save: a printed epoch is on disk if it was best
    if board is not None:
        board.close()
    if dist.world > 1:
        torch.distributed.barrier()  # the others wait for rank 0's last save
        torch.distributed.destroy_process_group()
    if not dist.main:
        return {"rank": dist.rank}
    summary["history"] = history
    return summary


def _log_epoch(board: Any, step: int, row: dict[str, Any], lr: float) -> None:
    """One epoch's scalars at optimizer step `step`."""
    for tag, key in (("train/loss", "train_loss"), ("val/error", "val_error"), ("test/error", "test_error"),
                     ("train/samples_per_s", "samples_per_s")):  # fmt: skip
        if row[key] is not None:
            board.add_scalar(tag, row[key], step)
    board.add_scalar("train/learning_rate", lr, step)
    board.flush()
