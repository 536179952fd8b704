"""Training a recurrent network (`paper_gru`, `rgb_gru`, `rgb_gru_x3`) on whole rounds, its encoder frozen.

`prediction-server train --network paper_gru --init ENCODER.safetensors --data DIR --test DIR` (the `train`
command; `train.train` hands a recurrent network to `train_recurrent`):

- the encoder (convolutions and fc + ReLU) comes from `--init`, a trained `paper_cnn` / `rgb_cnn` of the
  same preprocessing or another recurrent model's (or a recurrent model of the same network, to go on
  from), and stays as it is;
- every frame of the data sets is encoded once (in the training's precision); the data sets
  must hold whole rounds (`collect --keep 1`), every step of every episode, since the memory learns from
  frames in order;
- the memory and output layers learn over whole rounds (backpropagation through each round's frames, in fp32:
  bf16 rounding of a state would accumulate over hundreds of frames), `--batch-size` rounds a step, Adam or
  SGD with the `--schedule`; several memories on one encoder (`rgb_gru_x3`) each learn on their own loss;
  whole rounds are held out for validation, and the best epoch by validation error (per frame, each round
  played from a zero state; of an ensemble's mean policy) is saved atomically as soon as it is reached.

Why frozen: backpropagating through the convolutions of 500-frame rounds costs about ten times a frame
network's epoch on this CPU; the frozen encoder is the frame network's, trained on the same teacher.
Samples whose action the network has no output for (`backward`) stay in their round and are left out of the
loss and the errors (counted as dropped). The same seed gives the same model.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from prediction_server.config import TrainConfig
from prediction_server.epochs import epoch_row, save_best
from prediction_server.modelfile import ModelSpec, load_model
from prediction_server.networks import NETWORKS
from prediction_server.optim import make_optimizer
from prediction_server.preprocess import PREPROCESSING, precision_context
from protocol.atomicfile import atomic_write
from protocol.dataset import DatasetError, iter_shards, read_manifest

ENCODER_KEYS = ("features.", "head.1.")  # a frame network's encoder, by parameter name
ENCODE_BATCH = 256


@dataclass
class Rounds:
    """Whole rounds as their frames' codes (float16, (T, code) each) and labels (int64, (T,); -100 where the
    network has no output for the action)."""

    codes: list[np.ndarray]
    labels: list[np.ndarray]
    keys: list[tuple[int, int]]  # (seed, episode) of each round
    dropped: int = 0

    @property
    def frames(self) -> int:
        """Frames in all rounds."""
        return sum(len(y) for y in self.labels)

    def take(self, index: np.ndarray) -> Rounds:
        """The rounds at `index`, in that order."""
        return Rounds([self.codes[i] for i in index], [self.labels[i] for i in index], [self.keys[i] for i in index])


def encoder_from(init: str, module: nn.Module, spec: ModelSpec) -> tuple[str, dict[str, Any] | None, str]:
    """Load `init`'s weights into `module`: all of them from a model of the same recurrent network, else the
    encoder's from a model of the same preprocessing and encoder layers (a frame network, or a recurrent
    network of another memory: `rgb_gru_x3` on a trained `rgb_gru`'s encoder). Returns the file's version, world, and
    what was taken (`all` or `encoder`); a `ValueError` names what does not fit."""
    source, source_spec, version = load_model(init)
    if source_spec.network == spec.network:
        module.load_state_dict(source.state_dict())
        return version, source_spec.world, "all"
    if source_spec.preprocessing != spec.preprocessing:
        raise ValueError(f"--init {init} is a {source_spec.network} on {source_spec.preprocessing} frames; "
                         f"{spec.network} wants an encoder on {spec.preprocessing} frames")  # fmt: skip
    if tuple(source_spec.input_shape) != tuple(spec.input_shape):
        raise ValueError(f"--init {init} takes frames {source_spec.input_shape}, the data's are {spec.input_shape}")
    encoder = {k: v for k, v in source.state_dict().items() if k.startswith(ENCODER_KEYS)}
    own = {k: v for k, v in module.state_dict().items() if k.startswith(ENCODER_KEYS)}
    if encoder.keys() != own.keys() or any(encoder[k].shape != own[k].shape for k in own):
        raise ValueError(f"--init {init} ({source_spec.network}) has no encoder of {spec.network}'s layers")
    module.load_state_dict(encoder, strict=False)
    return version, source_spec.world, "encoder"


def encoder_digest(module: nn.Module, spec: ModelSpec, precision: str, device: torch.device) -> str:
    """What a frame's code depends on besides the frame: the encoder's weights, the preprocessing, the
    precision, the device, torch's threads and version (the last bit of a bf16 convolution may follow them)."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        if name.startswith(ENCODER_KEYS):
            h.update(name.encode())
            h.update(tensor.detach().float().cpu().numpy().tobytes())
    context = (spec.preprocessing, precision, device.type, torch.get_num_threads(), torch.__version__)
    h.update(repr(context).encode())
    return h.hexdigest()


def _shard_codes(frames: np.ndarray, module: nn.Module, spec: ModelSpec, precision: str,
                 device: torch.device) -> np.ndarray:  # fmt: skip
    """The frames' codes (N, code) float16 through `module.encode`."""
    preprocess = PREPROCESSING[spec.preprocessing]
    parts = []
    with torch.inference_mode(), precision_context(precision, device.type):
        for i in range(0, len(frames), ENCODE_BATCH):
            x = preprocess(frames[i : i + ENCODE_BATCH]).contiguous(memory_format=torch.channels_last)
            parts.append(module.encode(x.to(device)).float().cpu().numpy().astype(np.float16))
    return np.concatenate(parts)


def encode_rounds(dirs: list[str], module: nn.Module, spec: ModelSpec, precision: str,
                  device: torch.device, cache: str | None = None) -> Rounds:  # fmt: skip
    """Every frame of the data sets `dirs` through `module.encode`, grouped into rounds in step order; a
    `DatasetError` names a data set that holds only some frames of a round. With `cache`, each shard's codes
    are read from there when an earlier run with the same encoder (`encoder_digest`) stored them, and stored
    there otherwise (atomically; a file of the wrong shape is made again)."""
    codes: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    dropped = 0
    module.eval()
    digest = encoder_digest(module, spec, precision, device) if cache else ""
    if cache:
        os.makedirs(cache, exist_ok=True)
    for directory in dirs:
        manifest = read_manifest(directory)
        names = manifest["action_names"]
        mapping = np.array([spec.action_names.index(a) if a in spec.action_names else -100 for a in names])
        for entry, shard in zip(manifest["shards"], iter_shards(directory), strict=True):
            y = mapping[shard.actions].astype(np.int64)
            dropped += int((y < 0).sum())
            path = ""
            if cache:
                name = hashlib.sha256(f"{entry['sha256']}:{digest}".encode()).hexdigest()[:40]
                path = os.path.join(cache, f"codes-{name}.npy")
            z = _cached(path, len(y), getattr(module, "code_size", 0))
            if z is None:
                z = _shard_codes(shard.frames, module, spec, precision, device)
                if path:
                    buffer = io.BytesIO()
                    np.save(buffer, z, allow_pickle=False)
                    atomic_write(path, buffer.getvalue())
            for key in sorted(set(zip(shard.seed.tolist(), shard.episode.tolist(), strict=True))):
                rows = (shard.seed == key[0]) & (shard.episode == key[1])
                codes.setdefault((directory, *key), []).append((shard.step[rows], z[rows], y[rows]))  # type: ignore[arg-type]
    rounds = Rounds([], [], [], dropped)
    for (directory, seed, episode), pieces in sorted(codes.items(), key=lambda kv: (kv[0][0], kv[0][2])):
        steps = np.concatenate([p[0] for p in pieces])
        order = np.argsort(steps, kind="stable")
        if not np.array_equal(steps[order], np.arange(len(steps))):
            raise DatasetError(f"data set {directory} holds {len(steps)} frames of episode {episode} (seed {seed}), "
                               f"not steps 0..{len(steps) - 1}: a recurrent network trains on whole rounds "
                               "(collect with --keep 1)")  # fmt: skip
        rounds.codes.append(np.concatenate([p[1] for p in pieces])[order])
        rounds.labels.append(np.concatenate([p[2] for p in pieces])[order])
        rounds.keys.append((seed, episode))
    if not rounds.codes:
        raise DatasetError(f"the data sets {dirs} hold no frames")
    return rounds


def _cached(path: str, frames: int, code_size: int) -> np.ndarray | None:
    """The codes stored at `path` if they are there and of the right shape, else None."""
    if not path or not os.path.exists(path):
        return None
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    return z if z.shape == (frames, code_size) and z.dtype == np.float16 else None


def _padded(rounds: Rounds, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Codes (B, T, code) float32 and labels (B, T) of the rounds at `index`, padded to the longest (-100)."""
    longest = max(len(rounds.labels[i]) for i in index)
    x = np.zeros((len(index), longest, rounds.codes[index[0]].shape[1]), np.float32)
    y = np.full((len(index), longest), -100, np.int64)
    for row, i in enumerate(index):
        x[row, : len(rounds.labels[i])] = rounds.codes[i]
        y[row, : len(rounds.labels[i])] = rounds.labels[i]
    return torch.from_numpy(x), torch.from_numpy(y)


def sequence_error(module: nn.Module, rounds: Rounds | None, batch: int = 32) -> float | None:
    """Fraction of labelled frames whose argmax differs from the label, each round played from a zero state."""
    if rounds is None or not rounds.codes:
        return None
    module.eval()
    wrong = labelled = 0
    with torch.inference_mode():
        for start in range(0, len(rounds.codes), batch):
            x, y = _padded(rounds, np.arange(start, min(start + batch, len(rounds.codes))))
            mask = y >= 0
            wrong += int((module.sequence(x)[0].argmax(-1)[mask] != y[mask]).sum())
            labelled += int(mask.sum())
    return wrong / labelled if labelled else None


def member_losses(module: nn.Module, x: torch.Tensor, y: torch.Tensor) -> list[torch.Tensor]:
    """The cross-entropy of each member's logits over rounds `x` (B, T, code) with labels `y` (B, T; -100 left
    out): one loss for a plain network, one per member for an ensemble, which learns on its members' own losses
    and never on its mean policy's (that would train the members together, as one wider network)."""
    members = module.member_logits(x)[0]
    return [nn.functional.cross_entropy(z.reshape(-1, z.shape[-1]), y.reshape(-1), ignore_index=-100) for z in members]


def train_recurrent(cfg: TrainConfig, module: nn.Module, spec: ModelSpec, device: torch.device,
                    processes: int = 1) -> dict[str, Any]:  # fmt: skip
    """Train `module` (a fresh recurrent network of `spec`, on `device`) as the module docstring says; returns
    the summary written into the model file's `training` metadata."""
    if processes > 1:
        raise ValueError(f"{spec.network} trains in one process (its encoder is frozen; the rest is small)")
    if not cfg.init:
        raise ValueError(f"{spec.network} takes its encoder from --init: a trained "
                         f"{'rgb_cnn' if spec.preprocessing == 'rgb' else 'paper_cnn'}, or a {spec.network} to go "
                         "on from")  # fmt: skip
    init_version, init_world, taken = encoder_from(cfg.init, module, spec)
    if init_world is not None and init_world != spec.world:
        raise DatasetError(f"--init {cfg.init} was trained on world {init_world}; the data is world {spec.world}")
    module.to(device)
    rng = np.random.default_rng(cfg.seed)
    rounds = encode_rounds(cfg.data, module, spec, cfg.precision, device, cfg.code_cache)
    test = encode_rounds(cfg.test, module, spec, cfg.precision, device, cfg.code_cache) if cfg.test else None
    order = rng.permutation(len(rounds.codes))
    n_val = int(round(len(order) * cfg.val_split)) if cfg.val_split > 0 and len(order) > 1 else 0
    train_set, val_set = rounds.take(np.sort(order[n_val:])), rounds.take(np.sort(order[:n_val]))
    for name, p in module.named_parameters():
        p.requires_grad_(not name.startswith(ENCODER_KEYS))
    trainable = [p for p in module.parameters() if p.requires_grad]
    steps_per_epoch = -(-len(train_set.codes) // cfg.batch_size)
    optimizer, scheduler = make_optimizer(cfg, trainable, cfg.epochs * steps_per_epoch)
    history: list[dict[str, Any]] = []
    best, best_epoch, summary = float("inf"), -1, {}
    for epoch in range(1, cfg.epochs + 1):
        module.train()
        perm = rng.permutation(len(train_set.codes))
        total = seen = 0.0
        started = time.perf_counter()
        bar = tqdm(range(0, len(perm), cfg.batch_size), desc=f"epoch {epoch}/{cfg.epochs}", unit="batch",
                   leave=False, disable=cfg.quiet)  # fmt: skip
        for i in bar:
            x, y = _padded(train_set, perm[i : i + cfg.batch_size])
            losses = member_losses(module, x.to(device), y.to(device))
            optimizer.zero_grad(set_to_none=True)
            sum(losses).backward()  # the members' parameters are disjoint: each gets its own loss's gradient
            loss = sum(loss.detach() for loss in losses) / len(losses)  # a member's mean, as one network's
            optimizer.step()
            scheduler.step()
            frames = int((y >= 0).sum())
            total += float(loss.detach()) * frames
            seen += frames
            bar.set_postfix(loss=f"{total / max(seen, 1):.4f}")
        seconds = time.perf_counter() - started
        val_error = sequence_error(module, val_set)
        test_error = sequence_error(module, test)
        row = epoch_row(epoch, total / max(seen, 1), val_error, test_error, seen, seconds)
        history.append(row)
        score = val_error if val_error is not None else row["train_loss"]
        if score <= best:
            best, best_epoch = score, epoch
            fields = {
                "samples": train_set.frames,
                "rounds": len(train_set.codes),
                "processes": 1,
                "val_samples": val_set.frames,
                "dropped_samples": rounds.dropped,
                "init": {"path": cfg.init, "version": init_version, "taken": taken, "frozen": "encoder"},
            }
            summary = save_best(cfg, module, spec, fields, row, history)
        row["saved"] = best_epoch == epoch
        if not cfg.quiet:
            print(json.dumps(row), flush=True)
    summary["history"] = history
    return summary


def recurrent(name: str | None) -> bool:
    """Whether the network `name` trains here: on whole rounds, its encoder frozen (the networks with a memory,
    and `paper_gru_nomemory`, which has their layers without it)."""
    return name in NETWORKS and NETWORKS[name].recurrent
