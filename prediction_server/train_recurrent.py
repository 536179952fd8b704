"""Training a recurrent network (`paper_gru`, `rgb_gru`, `rgb_gru_x3`, ...) on whole rounds, its encoder frozen.

`prediction-server train --network paper_gru --init ENCODER.safetensors --data DIR --test DIR` (the `train`
command; `train.train` hands a recurrent network to `train_recurrent`):

- the encoder (convolutions and fc + ReLU) comes from `--init`, a trained `paper_cnn` / `rgb_cnn` of the
  same preprocessing or another recurrent model's (or a recurrent model of the same network, to go on
  from), and stays as it is (`rgb_gru_fc`: its convolutions; its fc layer learns with the memory, from the
  weights `--init` gave it);
- every frame of the data sets is encoded once (in the training's precision); the data sets
  must hold whole rounds (`collect --keep 1`), every step of every episode, since the memory learns from
  frames in order;
- with `--aux-goal W` the data sets must hold the teacher's targets (`collect --goal`), and a linear layer
  on each memory's outputs also fits where the teacher's target is (sin and cos of its bearing, its distance
  / 4 m, capped at 8 m) on every frame where the teacher heads for one, in view or not, its squared error
  weighted W beside the policy's cross-entropy: the memory is taught to keep a target that left the view.
  The layer is not saved (inference never reads it); the epoch lines report its loss (`aux_loss`, training;
  `val_aux_loss`, validation) and the bearing error where the target is out of view (`val_bearing_deg`);
- with `--unseen-weight W` (data collected with `--goal`) the policy's cross-entropy counts W times on the
  frames where the teacher heads for a target out of view (its frames unseen > 0), and once elsewhere: the
  demonstrations hold few of them (a disk leaves the teacher's view in ~10 % of its heading frames, the
  network's in a third), and they are where the memory must steer;
- with `--steer-weight W` (data collected with `--goal`) it counts W times on the frames where the teacher
  turns towards a target in view (its label a turn, its frames unseen 0): the frames where a disk is 3
  degrees or more off the heading, 5 % of the frames of its demonstrations (13 % of those in view; eat_disks'
  shipped model: 29-43 % wrong where the disk is 3-10 degrees off, against 0.5 % where it is straight
  ahead, though those late turns cost it no disks: RESULTS.md); `--steer-from-deg D` keeps only the turns
  to a target at least D degrees off (the wide turns: the teacher making them in the network's rounds gives
  eat_disks' network +3.0 points, making the late ones -0.9);
- with `--mirror` (data collected with `--goal`) every training round is also learnt mirrored left to right
  (frames flipped, turns swapped, bearings negated; its frames' codes are the frozen encoder's of the flipped
  frames, kept in the code cache beside the others): the teacher's search turns left, so that a target
  comes into its view on the left more often than on the right, and the right's frames are the fewer
  (eat_disks: 4 in view on the left to 1 on the right where the target is 3 degrees or more off); the
  mirrored rounds' search frames are left out of the loss (they would teach a search to the right) and
  feed the memory only (so that, against the heading frames, the search frames count half as much as
  without the mirror: `--search-weight 2` restores the balance); validation rounds stay as they are;
- with `--search-weight W` (data collected with `--goal`) it counts W times on the frames where the teacher
  heads for no target (it searches), in every round;
- with `--dagger-search-weight W` (data collected with `--goal`) it counts W times on the frames where the
  teacher heads for no target (it searches) in rounds another policy drove (DAgger: source other than demo):
  on the network's own rounds the teacher searches in more than half the frames, and its search there
  follows what it knows, not what the frames show (0: those labels are left out; the frames still feed the
  memory);
- a network whose memory reads the previous action (`rgb_gru_act`) is fed the actions performed: a data
  set's `taken` where it records them (DAgger rounds the network drove), else its labels (teacher-driven data
  without `--noise` only); `--action-dropout P` hides each with probability P
  in training (zeros, as at a round's start), against a policy that learns to copy its last action;
  `rgb_gru_track` feeds them to its tracker instead, which learns from `--aux-goal` alone (its layer is
  then the model's own, and saved: the policy reads it); `rgb_gru_track_known`'s tracker also fits whether
  the teacher heads for a target (a logit, its binary cross-entropy over every frame added to the squared
  error; `val_known_error`: the fraction of validation frames where it says wrong);
- `--code-dropout P` drops each number of the frozen encoder's output (`rgb_gru_fc`: of its convolutions')
  with probability P at every training frame, scaling the rest by 1 / (1 - P) (inverted dropout), against a
  memory that overfits its rounds; validation, test and play read the codes whole;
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
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from prediction_server.config import TrainConfig
from prediction_server.epochs import epoch_row, save_best
from prediction_server.modelfile import ModelSpec, load_model
from prediction_server.networks import GOAL_OUTPUTS, feeds_argmax, mean_policy
from prediction_server.optim import make_optimizer
from prediction_server.preprocess import PREPROCESSING, precision_context
from protocol.atomicfile import atomic_write
from protocol.dataset import DatasetError, iter_shards, read_manifest

TURNS = ("turn_left", "turn_right")  # the labels --steer-weight counts where a target is in view

ENCODER_KEYS = ("features.", "head.1.")  # a frame network's encoder, by parameter name
ENCODE_BATCH = 256


@dataclass
class Rounds:
    """Whole rounds as their frames' codes (float16, (T, code) each) and labels (int64, (T,); -100 where the
    network has no output for the action); with `taken` the actions performed (the same shape; None: the
    labels are the actions performed)."""

    codes: list[np.ndarray]
    labels: list[np.ndarray]
    keys: list[tuple[int, int]]  # (seed, episode) of each round
    dropped: int = 0
    goals: list[np.ndarray] | None = None  # (T, 3) float32 each: the data sets' `goal` (read with `goals=True`)
    taken: list[np.ndarray] | None = None  # (T,) int64 each (read with `taken=True`)
    driven: list[bool] = field(default_factory=list)  # each round: another policy drove it (source not demo)
    mirrored: list[bool] = field(default_factory=list)  # each round: a data set's round mirrored left to right

    def __post_init__(self) -> None:
        if not self.driven:  # not given: the teacher drove every round
            self.driven = [False] * len(self.codes)
        if not self.mirrored:
            self.mirrored = [False] * len(self.codes)

    @property
    def frames(self) -> int:
        """Frames in all rounds."""
        return sum(len(y) for y in self.labels)

    def take(self, index: np.ndarray) -> Rounds:
        """The rounds at `index`, in that order."""
        goals = None if self.goals is None else [self.goals[i] for i in index]
        taken = None if self.taken is None else [self.taken[i] for i in index]
        return Rounds([self.codes[i] for i in index], [self.labels[i] for i in index], [self.keys[i] for i in index],
                      goals=goals, taken=taken, driven=[self.driven[i] for i in index],
                      mirrored=[self.mirrored[i] for i in index])  # fmt: skip

    def __add__(self, other: Rounds) -> Rounds:
        """These rounds, then `other`'s (both with goals or both without, and the same for `taken`)."""
        if (self.goals is None) != (other.goals is None) or (self.taken is None) != (other.taken is None):
            raise ValueError("rounds with goals (or taken) and rounds without cannot be joined")
        return Rounds(self.codes + other.codes, self.labels + other.labels, self.keys + other.keys,
                      self.dropped + other.dropped, None if self.goals is None else self.goals + other.goals,  # type: ignore[operator]
                      None if self.taken is None else self.taken + other.taken,  # type: ignore[operator]
                      self.driven + other.driven, self.mirrored + other.mirrored)  # fmt: skip


class _Piece(NamedTuple):
    """The frames of one round that one shard holds, in the shard's order."""

    steps: np.ndarray
    codes: np.ndarray
    labels: np.ndarray
    performed: np.ndarray  # the actions performed: the data set's `taken`, or its labels
    driven: bool  # another policy drove some of these frames
    goals: np.ndarray | None


def encoder_from(init: str, module: nn.Module, spec: ModelSpec,
                 encoder_only: bool = False) -> tuple[str, dict[str, Any] | None, str]:  # fmt: skip
    """Load `init`'s weights into `module`: all of them from a model of the same recurrent network (unless
    `encoder_only`), else the encoder's from a model of the same preprocessing and encoder layers (a frame
    network, or a recurrent network of another memory: `rgb_gru_x3` on a trained `rgb_gru`'s encoder). Returns
    the file's version, world, and what was taken (`all` or `encoder`); a `ValueError` names what does not
    fit."""
    source, source_spec, version = load_model(init)
    if source_spec.network == spec.network and not encoder_only:
        theirs, mine = getattr(source, "heads", 1), getattr(module, "heads", 1)
        if theirs != mine:
            raise ValueError(f"--init {init} is a {spec.network} of {theirs} members (an ensemble), this training's "
                             f"has {mine}: go on from one of its members' files, or take its encoder alone with "
                             "encoder_only")  # fmt: skip
        theirs, mine = getattr(source, "memory", None), getattr(module, "memory", None)
        if theirs != mine:
            raise ValueError(f"--init {init} is a {spec.network} of memory {theirs}, this training's has {mine}: "
                             f"set memory = {theirs} in the recipe to go on from it, or take its encoder alone with "
                             "encoder_only")  # fmt: skip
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


def frozen_keys(module: nn.Module) -> tuple[str, ...]:
    """The names (prefixes) of the parameters that training leaves as `--init` gave them: what the network's
    encoder part says (the encoder, or an encoder whose fc layer learns: its convolutions alone)."""
    return tuple(getattr(module, "frozen", ENCODER_KEYS))


def encoder_digest(module: nn.Module, spec: ModelSpec, precision: str, device: torch.device) -> str:
    """What a frame's code depends on besides the frame: the encoder's weights, the preprocessing, the
    precision, the device, torch's threads and version (the last bit of a bf16 convolution may follow them)."""
    h = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        if name.startswith(frozen_keys(module)):
            h.update(name.encode())
            h.update(tensor.detach().float().cpu().numpy().tobytes())
    context = (spec.preprocessing, precision, device.type, torch.get_num_threads(), torch.__version__)
    h.update(repr(context).encode())
    return h.hexdigest()


def shard_codes(frames: np.ndarray, module: nn.Module, spec: ModelSpec, precision: str,
                 device: torch.device, mirror: bool = False) -> np.ndarray:  # fmt: skip
    """The frames' codes (N, code) float16 through `module.encode` (with `mirror`, of the frames flipped left
    to right)."""
    preprocess = PREPROCESSING[spec.preprocessing]
    parts = []
    with torch.inference_mode(), precision_context(precision, device.type):
        for i in range(0, len(frames), ENCODE_BATCH):
            batch = frames[i : i + ENCODE_BATCH]
            if mirror:
                batch = np.ascontiguousarray(batch[:, :, ::-1])
            x = preprocess(batch).contiguous(memory_format=torch.channels_last)
            parts.append(module.encode(x.to(device)).float().cpu().numpy().astype(np.float16))
    return np.concatenate(parts)


MIRRORED = {"turn_left": "turn_right", "turn_right": "turn_left"}  # an action seen in a mirror; others as they are


def encode_rounds(dirs: list[str], module: nn.Module, spec: ModelSpec, precision: str, device: torch.device,
                  cache: str | None = None, goals: bool = False, taken: bool = False,
                  mirror: bool = False) -> Rounds:  # fmt: skip
    """Every frame of the data sets `dirs` through `module.encode`, grouped into rounds in step order (with
    `goals`, their `goal` rows too; with `taken`, the actions performed, which a `last_action` network reads:
    a data set's `taken` where it records them, else its labels); a `DatasetError` names a data set that holds
    only some frames of a round, or with `goals` one collected without them, or with `taken` one that does not
    record the actions performed and whose labels are not them: frames the teacher did not drive (source
    other than demo) or collected with `--noise`. With `cache`, each shard's codes
    are read from there when an earlier run with the same encoder (`encoder_digest`) stored them, and stored
    there otherwise (atomically; a file of the wrong shape is made again). With `mirror`, every round is
    mirrored left to right: its frames flipped, its turns swapped (labels and actions performed), its
    targets' bearings negated; the rounds come in the same order as without, marked `mirrored`."""
    codes: dict[tuple[str, int, int], list[_Piece]] = {}
    dropped = 0
    module.eval()
    digest = encoder_digest(module, spec, precision, device) if cache else ""
    if cache:
        os.makedirs(cache, exist_ok=True)
    for directory in dirs:
        manifest = read_manifest(directory)
        if goals and not manifest.get("goal"):
            raise DatasetError(f"data set {directory} holds no teacher targets (goal), which aux_goal, "
                               "unseen_weight, steer_weight, search_weight, mirror and dagger_search_weight "
                               "read: collect it with --goal")  # fmt: skip
        recorded = taken and bool(manifest.get("taken"))  # else the labels must be the actions performed
        if taken and not recorded and manifest.get("noise"):
            raise DatasetError(f"data set {directory} was collected with --noise: its labels are the teacher's, "
                               f"not the actions taken, which {spec.network} reads as its previous action")  # fmt: skip
        names = manifest["action_names"]
        seen = [MIRRORED.get(a, a) if mirror else a for a in names]
        mapping = np.array([spec.action_names.index(a) if a in spec.action_names else -100 for a in seen])
        for entry, shard in zip(manifest["shards"], iter_shards(directory), strict=True):
            y = mapping[shard.actions].astype(np.int64)
            if taken and not recorded and (shard.source != "demo").any():
                raise DatasetError(f"data set {directory} holds frames the teacher did not drive (source "
                                   f"{sorted(set(shard.source.tolist()) - {'demo'})}): their labels are not the "
                                   f"actions taken, which {spec.network} reads as its previous action")  # fmt: skip
            dropped += int((y < 0).sum())
            path = ""
            if cache:
                key = f"{entry['sha256']}:{digest}" + (":mirror" if mirror else "")
                name = hashlib.sha256(key.encode()).hexdigest()[:40]
                path = os.path.join(cache, f"codes-{name}.npy")
            z = _cached(path, len(y), getattr(module, "code_size", 0))
            if z is None:
                z = shard_codes(shard.frames, module, spec, precision, device, mirror)
                if path:
                    buffer = io.BytesIO()
                    np.save(buffer, z, allow_pickle=False)
                    atomic_write(path, buffer.getvalue())
            for key in sorted(set(zip(shard.seed.tolist(), shard.episode.tolist(), strict=True))):
                rows = (shard.seed == key[0]) & (shard.episode == key[1])
                performed = mapping[shard.taken[rows]].astype(np.int64) if recorded else y[rows]  # type: ignore[index]
                driven = bool((shard.source[rows] != "demo").any())
                goal = shard.goal[rows] if goals else None  # type: ignore[index]
                if goal is not None and mirror:
                    goal = goal * np.array([1, -1, 1], goal.dtype)  # the bearing, positive to the left
                piece = _Piece(shard.step[rows], z[rows], y[rows], performed, driven, goal)
                codes.setdefault((directory, *key), []).append(piece)
    rounds = Rounds([], [], [], dropped, [] if goals else None, [] if taken else None, [], [])
    for (directory, seed, episode), pieces in sorted(codes.items(), key=lambda kv: (kv[0][0], kv[0][2])):
        steps = np.concatenate([p.steps for p in pieces])
        order = np.argsort(steps, kind="stable")
        if not np.array_equal(steps[order], np.arange(len(steps))):
            raise DatasetError(f"data set {directory} holds {len(steps)} frames of episode {episode} (seed {seed}), "
                               f"not steps 0..{len(steps) - 1}: a recurrent network trains on whole rounds "
                               "(collect with --keep 1)")  # fmt: skip
        rounds.codes.append(np.concatenate([p.codes for p in pieces])[order])
        rounds.labels.append(np.concatenate([p.labels for p in pieces])[order])
        rounds.keys.append((seed, episode))
        if rounds.taken is not None:
            rounds.taken.append(np.concatenate([p.performed for p in pieces])[order])
        rounds.driven.append(any(p.driven for p in pieces))
        rounds.mirrored.append(mirror)
        if rounds.goals is not None:
            rounds.goals.append(np.concatenate([p.goals for p in pieces])[order])  # type: ignore[misc]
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


def padded(rounds: Rounds, index: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Codes (B, T, code) float32, labels (B, T), the actions performed (B, T; the labels where the rounds do
    not record them) and with goals their `goal_targets` (B, T, 4; NaN: none) of the rounds at `index`, padded
    to the longest (labels and actions -100, targets NaN)."""
    longest = max(len(rounds.labels[i]) for i in index)
    x = np.zeros((len(index), longest, rounds.codes[index[0]].shape[1]), np.float32)
    y = np.full((len(index), longest), -100, np.int64)
    a = None if rounds.taken is None else np.full((len(index), longest), -100, np.int64)
    g = None if rounds.goals is None else np.full((len(index), longest, GOAL_OUTPUTS + 1), np.nan, np.float32)
    for row, i in enumerate(index):
        x[row, : len(rounds.labels[i])] = rounds.codes[i]
        y[row, : len(rounds.labels[i])] = rounds.labels[i]
        if a is not None and rounds.taken is not None:
            a[row, : len(rounds.labels[i])] = rounds.taken[i]
        if g is not None and rounds.goals is not None:
            g[row, : len(rounds.labels[i])] = goal_targets(rounds.goals[i])
    labels = torch.from_numpy(y)
    performed = labels if a is None else torch.from_numpy(a)
    return torch.from_numpy(x), labels, performed, None if g is None else torch.from_numpy(g)


GOAL_CAP_M = 8.0  # distances beyond are fitted as this far
GOAL_SCALE_M = 4.0


def goal_targets(goal: np.ndarray) -> np.ndarray:
    """A data set's `goal` rows (distance m, bearing rad, frames unseen) → what the auxiliary layer fits: (sin
    bearing, cos bearing, min(distance, 8 m) / 4 m; NaN where the teacher heads for no target), and whether it
    heads for one (1.0 or 0.0: what a `track_known` tracker's fourth output fits)."""
    distance, bearing = goal[:, 0], goal[:, 1]
    known = (~np.isnan(distance)).astype(goal.dtype)
    where = [np.sin(bearing), np.cos(bearing), np.minimum(distance, GOAL_CAP_M) / GOAL_SCALE_M]
    return np.stack([*where, known], axis=1)


def aux_heads(module: nn.Module) -> nn.ModuleList:
    """One linear layer per member, from its memory's outputs to `goal_targets` (not part of the model); a
    `tracker` network's own `track_out` of each member, on its tracker's outputs (part of the model, which the
    policy reads)."""
    if bool(getattr(module, "tracker_part", None)):
        return nn.ModuleList(module.track_outs())
    return nn.ModuleList(nn.Linear(module.memory, GOAL_OUTPUTS) for _ in range(module.heads))


def aux_loss(heads: nn.ModuleList, memories: list[torch.Tensor], targets: torch.Tensor) -> list[torch.Tensor]:
    """Each member's mean squared error of `heads`' first three outputs on its memory's outputs against
    `targets`' first three columns (B, T, 3 or 4: `goal_targets`), over the frames that have a target (zero
    when none has); a head of four outputs (`track_known`) adds the binary cross-entropy of its fourth, a
    logit, against the fourth column over every frame that has one (not NaN: padding)."""
    mask = ~torch.isnan(targets[..., 0])
    wanted = targets[mask][:, :GOAL_OUTPUTS]
    known = ~torch.isnan(targets[..., GOAL_OUTPUTS]) if targets.shape[-1] > GOAL_OUTPUTS else None
    losses = []
    for head, memory in zip(heads, memories, strict=True):
        said = head(memory)
        loss = nn.functional.mse_loss(said[mask][:, :GOAL_OUTPUTS], wanted) if len(wanted) else said.sum() * 0.0
        if said.shape[-1] > GOAL_OUTPUTS and known is not None and bool(known.any()):
            loss = loss + nn.functional.binary_cross_entropy_with_logits(said[known][:, GOAL_OUTPUTS],
                                                                         targets[known][:, GOAL_OUTPUTS])  # fmt: skip
        losses.append(loss)
    return losses


def sequence_error(module: nn.Module, rounds: Rounds | None, batch: int = 32,
                   heads: nn.ModuleList | None = None) -> tuple[float | None, dict[str, float]]:  # fmt: skip
    """Fraction of labelled frames whose argmax differs from the label, each round played from a zero state;
    with the rounds' goals also that fraction on the frames whose target is out of view (`unseen_error`); with
    the auxiliary `heads` also their loss (`aux_loss`, the members' mean) and the mean bearing error in
    degrees of the first member where the target is out of view (`bearing_deg`), and with heads of four outputs
    (`track_known`) the fraction of frames where the first member's fourth says wrongly whether there is a
    target (`known_error`)."""
    if rounds is None or not rounds.codes:
        return None, {}
    module.eval()
    wrong = labelled = wrong_away = labelled_away = 0
    aux_total = targets = unseen = 0.0
    bearing_error = 0.0
    known_wrong = known_frames = 0
    with torch.inference_mode():
        for start in range(0, len(rounds.codes), batch):
            index = np.arange(start, min(start + batch, len(rounds.codes)))
            x, y, performed, g = padded(rounds, index)
            logits, memories, _ = module.member_outputs(x, actions=performed)
            mean = mean_policy(logits)
            mask = y >= 0
            missed = mean.argmax(-1) != y
            wrong += int(missed[mask].sum())
            labelled += int(mask.sum())
            if g is None:
                continue
            away = torch.from_numpy(_out_of_view(rounds, index, g.shape[1]))
            wrong_away += int(missed[mask & away].sum())
            labelled_away += int((mask & away).sum())
            if heads is None:
                continue
            has = ~torch.isnan(g[..., 0])
            n = int(has.sum())
            aux_total += float(sum(aux_loss(heads, memories, g))) / len(heads) * n
            targets += n
            if heads[0].out_features > GOAL_OUTPUTS:  # a tracker that says whether there is a target
                real = ~torch.isnan(g[..., GOAL_OUTPUTS])
                said = heads[0](memories[0][real])[:, GOAL_OUTPUTS] > 0
                known_wrong += int((said != (g[real][:, GOAL_OUTPUTS] > 0.5)).sum())
                known_frames += int(real.sum())
            away &= has
            if int(away.sum()):
                p, t = heads[0](memories[0][away]), g[away]
                diff = torch.atan2(p[:, 0], p[:, 1]) - torch.atan2(t[:, 0], t[:, 1])
                bearing_error += float(torch.rad2deg(torch.atan2(diff.sin(), diff.cos()).abs()).sum())
                unseen += int(away.sum())
    error = wrong / labelled if labelled else None
    extras = {"unseen_error": wrong_away / labelled_away} if labelled_away else {}
    if heads is not None and targets:
        extras["aux_loss"] = aux_total / targets
        extras["bearing_deg"] = bearing_error / unseen if unseen else float("nan")
    if known_frames:
        extras["known_error"] = known_wrong / known_frames
    return error, extras


def split_rounds(n: int, val_split: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The training and validation rounds' indices (each sorted) among `n`: `val_split` of them held out.

    The one split a recurrent training makes, drawn first from its seed's generator, so that a script given
    a model's seed and `val_split` finds the rounds its training held out.
    """
    order = rng.permutation(n)
    n_val = int(round(n * val_split)) if val_split > 0 and n > 1 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def frame_weights(rounds: Rounds, index: np.ndarray, longest: int, unseen: float, driven_search: float,
                  steer: float = 1.0, turns: tuple[int, ...] = (), search: float = 1.0,
                  steer_from_deg: float = 0.0) -> torch.Tensor | None:  # fmt: skip
    """(B, T) float32 weights of the policy's loss on the rounds at `index` (None: every frame alike): `unseen`
    where the teacher heads for a target out of view, `steer` where it heads for one in view at least
    `steer_from_deg` off the heading and its label is one of `turns` (it turns towards it), `search` where it
    heads for none (it searches), times `driven_search` there in a round another policy drove, 1 elsewhere; 0
    where it searches in a mirrored round (its search turns one way, which a mirror would turn into the other)."""
    plain = unseen == 1 and driven_search == 1 and steer == 1 and search == 1
    if plain and not any(rounds.mirrored[i] for i in index):
        return None
    weights = np.where(_out_of_view(rounds, index, longest), unseen, 1.0)
    assert rounds.goals is not None
    for row, i in enumerate(index):
        goal = rounds.goals[i]
        mine = weights[row, : len(goal)]  # a view: this round's frames
        searching = np.isnan(goal[:, 0])
        if steer != 1:
            wide = np.abs(goal[:, 1]) >= math.radians(steer_from_deg)  # NaN (no target) is not wide
            mine[(goal[:, 2] == 0) & np.isin(rounds.labels[i], turns) & wide] = steer  # NaN is not 0 either
        mine[searching] *= search * (driven_search if rounds.driven[i] else 1.0)
        if rounds.mirrored[i]:
            mine[searching] = 0.0
    return torch.from_numpy(weights.astype(np.float32))


def _out_of_view(rounds: Rounds, index: np.ndarray, longest: int) -> np.ndarray:
    """(B, T) bool: the frames whose target is out of view (frames unseen > 0) of the rounds at `index`."""
    assert rounds.goals is not None
    away = np.zeros((len(index), longest), bool)
    for row, i in enumerate(index):
        away[row, : len(rounds.goals[i])] = rounds.goals[i][:, 2] > 0
    return away


def member_losses(
    module: nn.Module,
    x: torch.Tensor,
    y: torch.Tensor,
    goal: torch.Tensor | None = None,
    heads: nn.ModuleList | None = None,
    weight: float = 0.0,
    actions: torch.Tensor | None = None,
    frame_weights: torch.Tensor | None = None,
) -> tuple[list[torch.Tensor], float]:
    """The loss of each member over rounds `x` (B, T, code) with labels `y` (B, T; -100 left out): the
    cross-entropy of its logits (with `frame_weights` (B, T), their weighted mean over the labelled frames),
    plus with the auxiliary `heads` `weight` times their squared error on the `goal` targets (B, T, 3); and
    the auxiliary loss, the members' mean (0 without). A `last_action` network reads `actions` as the actions
    taken (default `y`; -100 where one is hidden). One loss for a plain network, one per member for an
    ensemble, which learns on its members' own losses and never on its mean policy's (that would train the
    members together, as one wider network)."""
    logits, memories, _ = module.member_outputs(x, actions=y if actions is None else actions)
    if frame_weights is None:
        losses = [nn.functional.cross_entropy(z.reshape(-1, z.shape[-1]), y.reshape(-1), ignore_index=-100)
                  for z in logits]  # fmt: skip
    else:
        w = frame_weights.reshape(-1) * (y.reshape(-1) >= 0)
        losses = [(nn.functional.cross_entropy(z.reshape(-1, z.shape[-1]), y.reshape(-1), ignore_index=-100,
                                               reduction="none") * w).sum() / w.sum().clamp_min(1e-12)
                  for z in logits]  # fmt: skip
    if heads is None or goal is None:
        return losses, 0.0
    aux = aux_loss(heads, memories, goal)
    mean = float(sum(a.detach() for a in aux)) / len(aux)
    return [loss + weight * a for loss, a in zip(losses, aux, strict=True)], mean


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
    init_version, init_world, taken = encoder_from(cfg.init, module, spec, cfg.encoder_only)
    if init_world is not None and init_world != spec.world:
        raise DatasetError(f"--init {cfg.init} was trained on world {init_world}; the data is world {spec.world}")
    module.to(device)
    rng = np.random.default_rng(cfg.seed)
    if cfg.aux_goal < 0 or (cfg.aux_goal and not module.remember):
        raise ValueError(f"aux_goal is a weight >= 0 for a network with a memory, got {cfg.aux_goal} for "
                         f"{spec.network}")  # fmt: skip
    reads_actions = feeds_argmax(module)  # and in training, the actions performed (`taken`, else the labels)
    if bool(getattr(module, "tracker_part", None)) and not cfg.aux_goal:
        raise ValueError(f"{spec.network}'s tracker learns only from aux_goal (a weight > 0, on data collected "
                         "with --goal)")  # fmt: skip
    if cfg.unseen_weight <= 0:
        raise ValueError(f"unseen_weight is a weight > 0 (1: every frame alike), got {cfg.unseen_weight}")
    if cfg.dagger_search_weight < 0:
        raise ValueError(f"dagger_search_weight is a weight >= 0 (1: every frame alike), got "
                         f"{cfg.dagger_search_weight}")  # fmt: skip
    if cfg.search_weight <= 0:
        raise ValueError(f"search_weight is a weight > 0 (1: every frame alike), got {cfg.search_weight}")
    if cfg.steer_weight <= 0:
        raise ValueError(f"steer_weight is a weight > 0 (1: every frame alike), got {cfg.steer_weight}")
    if not 0 <= cfg.steer_from_deg < 180 or (cfg.steer_from_deg and cfg.steer_weight == 1):
        raise ValueError(f"steer_from_deg is an angle in [0, 180) degrees that narrows steer_weight (not 1), "
                         f"got {cfg.steer_from_deg} with steer_weight {cfg.steer_weight}")  # fmt: skip
    turns = tuple(i for i, name in enumerate(spec.action_names) if name in TURNS)
    goals = (cfg.aux_goal > 0 or cfg.unseen_weight != 1 or cfg.dagger_search_weight != 1 or cfg.steer_weight != 1
             or cfg.search_weight != 1 or cfg.mirror)  # fmt: skip
    if not 0 <= cfg.action_dropout < 1 or (cfg.action_dropout and not reads_actions):
        raise ValueError(f"action_dropout is a probability in [0, 1) for a network that reads its previous "
                         f"action (rgb_gru_act), got {cfg.action_dropout} for {spec.network}")  # fmt: skip
    if not 0 <= cfg.code_dropout < 1:
        raise ValueError(f"code_dropout is a probability in [0, 1), got {cfg.code_dropout}")
    hide = torch.Generator().manual_seed(cfg.seed)  # which previous actions --action-dropout hides, and codes
    rounds = encode_rounds(cfg.data, module, spec, cfg.precision, device, cfg.code_cache, goals, reads_actions)
    mirrored = None
    if cfg.mirror:
        mirrored = encode_rounds(cfg.data, module, spec, cfg.precision, device, cfg.code_cache, goals, reads_actions,
                                 mirror=True)  # fmt: skip
        assert mirrored.keys == rounds.keys
    test = None
    if cfg.test:
        test = encode_rounds(cfg.test, module, spec, cfg.precision, device, cfg.code_cache, taken=reads_actions)
    heads = aux_heads(module).to(device) if cfg.aux_goal > 0 else None
    train_idx, val_idx = split_rounds(len(rounds.codes), cfg.val_split, rng)
    train_set, val_set = rounds.take(train_idx), rounds.take(val_idx)
    if mirrored is not None:  # the training rounds' mirrors; validation stays as the data sets hold it
        train_set = train_set + mirrored.take(train_idx)
    for name, p in module.named_parameters():
        p.requires_grad_(not name.startswith(frozen_keys(module)))
    trainable = [p for p in module.parameters() if p.requires_grad]
    if heads is not None:  # a tracker's head is the model's own, and trainable already
        trainable += [p for p in heads.parameters() if not any(p is q for q in trainable)]
    steps_per_epoch = -(-len(train_set.codes) // cfg.batch_size)
    optimizer, scheduler = make_optimizer(cfg, trainable, cfg.epochs * steps_per_epoch)
    history: list[dict[str, Any]] = []
    best, best_epoch, summary = float("inf"), -1, {}
    for epoch in range(1, cfg.epochs + 1):
        module.train()
        perm = rng.permutation(len(train_set.codes))
        total = seen = aux_total = 0.0
        started = time.perf_counter()
        bar = tqdm(range(0, len(perm), cfg.batch_size), desc=f"epoch {epoch}/{cfg.epochs}", unit="batch",
                   leave=False, disable=cfg.quiet)  # fmt: skip
        for i in bar:
            x, y, performed, g = padded(train_set, perm[i : i + cfg.batch_size])
            shown = performed
            if cfg.action_dropout:  # a hidden action at frame t is a zero input at t + 1
                shown = performed.masked_fill(torch.rand(y.shape, generator=hide) < cfg.action_dropout, -100)
            if cfg.code_dropout:  # inverted dropout: the expected code is the one play reads
                x = x * (torch.rand(x.shape, generator=hide) >= cfg.code_dropout) / (1 - cfg.code_dropout)
            weights = frame_weights(train_set, perm[i : i + cfg.batch_size], y.shape[1], cfg.unseen_weight,
                                    cfg.dagger_search_weight, cfg.steer_weight, turns, cfg.search_weight,
                                    cfg.steer_from_deg)  # fmt: skip
            losses, aux = member_losses(module, x.to(device), y.to(device), None if g is None else g.to(device),
                                        heads, cfg.aux_goal, shown.to(device),
                                        None if weights is None else weights.to(device))  # fmt: skip
            optimizer.zero_grad(set_to_none=True)
            sum(losses).backward()  # the members' parameters are disjoint: each gets its own loss's gradient
            # a member's mean, as one network's: the policy's cross-entropy alone (the auxiliary loss is `aux`)
            loss = sum(loss.detach() for loss in losses) / len(losses) - cfg.aux_goal * aux
            optimizer.step()
            scheduler.step()
            frames = int((y >= 0).sum())
            total += float(loss.detach()) * frames
            aux_total += aux * frames
            seen += frames
            bar.set_postfix(loss=f"{total / max(seen, 1):.4f}")
        seconds = time.perf_counter() - started
        val_error, val_aux = sequence_error(module, val_set, heads=heads)
        test_error, _ = sequence_error(module, test)
        row = epoch_row(epoch, total / max(seen, 1), val_error, test_error, seen, seconds)
        if heads is not None:
            row["aux_loss"] = round(aux_total / max(seen, 1), 5)  # per labelled frame, as `train_loss`
        row.update({f"val_{k}": None if math.isnan(v) else round(v, 5) for k, v in val_aux.items()})
        history.append(row)
        score = val_error if val_error is not None else row["train_loss"]
        if score <= best:
            best, best_epoch = score, epoch
            fields = {
                "samples": train_set.frames,
                "rounds": len(train_set.codes),
                "processes": 1,
                "val_samples": val_set.frames,
                "mirrored_rounds": sum(train_set.mirrored),
                "dropped_samples": rounds.dropped,
                "init": {
                    "path": cfg.init,
                    "version": init_version,
                    "taken": taken,
                    "frozen": "encoder" if frozen_keys(module) == ENCODER_KEYS else "convolutions",
                },
            }
            if heads is not None:
                targets = "sin, cos of bearing; distance / 4 m, <= 8 m"
                if any(t.out_features > GOAL_OUTPUTS for t in getattr(module, "track_outs", list)()):
                    targets += "; whether there is a target (logit)"
                fields["aux_goal"] = {"weight": cfg.aux_goal, "targets": targets,
                                      "saved": bool(bool(getattr(module, "tracker_part", None)))}  # fmt: skip
            summary = save_best(cfg, module, spec, fields, row, history)
        row["saved"] = best_epoch == epoch
        if not cfg.quiet:
            print(json.dumps(row), flush=True)
    summary["history"] = history
    return summary
