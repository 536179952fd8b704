"""Demonstration data sets on disk, shared by the agent client (writer) and the trainer (reader).

A data set is a directory:

    manifest.json          what is in it (written last, atomically)
    shard-000000.npz       numpy arrays, one row per sample
    shard-000001.npz       ...

Each shard holds `frames` (N, H, W, 3) uint8 RGB, `actions` (N,) uint8 indices into the manifest's
`action_names`, and per-sample `task` and `source` (unicode), `seed`, `episode` (int64) and `step`
(int32). A data set collected with the teacher's targets (`goal` in the manifest) holds `goal` too: (N, 3)
float32 of the target the teacher heads for at that frame, its distance (m), bearing (radians from the
agent's heading, positive to the left) and frames since it last showed (0 in view), all NaN while the
teacher searches. A data set that records the actions performed (`taken` in the manifest) holds `taken` too:
(N,) uint8 indices of the action the agent performed at that frame, which differ from `actions` (the teacher's
labels) where another policy drove (DAgger: the network acts, the teacher labels).

A shard is written under a temporary name and renamed, then the manifest is replaced the same way, so a killed
writer leaves the data set as it was after its last complete shard. Shards the manifest does not list are
ignored (and removed by a resuming writer). Readers check every shard against the manifest (sample count,
SHA-256) and name the file that is wrong.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.atomicfile import atomic_write, remove_leftovers

FORMAT = "activenav-dataset"
VERSION = 1
SOURCES = ("demo", "active", "dagger", "random")  # the built-in ones; a query strategy names its own
SOURCE_NAME = re.compile(r"[a-z][a-z0-9_]{0,31}")
MANIFEST = "manifest.json"


class DatasetError(Exception):
    """A data set on disk is missing, corrupt or does not match what the reader expects."""


@dataclass
class Samples:
    """Arrays of samples (all of the same length)."""

    frames: np.ndarray
    actions: np.ndarray
    task: np.ndarray
    source: np.ndarray
    seed: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    goal: np.ndarray | None = None  # (N, 3) float32: the teacher's target (a data set collected with `goal`)
    taken: np.ndarray | None = None  # (N,) uint8: the action performed (a data set that records it)

    def __len__(self) -> int:
        return len(self.actions)

    def take(self, index: np.ndarray) -> Samples:
        """The samples at `index` (an index array or a boolean mask)."""
        return Samples(**{k: None if (v := getattr(self, k)) is None else v[index] for k in self.__dataclass_fields__})

    @staticmethod
    def concatenate(parts: Sequence[Samples]) -> Samples:
        """One Samples from many (with `goal` or `taken` if every part has it)."""
        joined = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ARRAYS}
        for key in OPTIONAL:
            pieces = [getattr(p, key) for p in parts]
            joined[key] = None if any(x is None for x in pieces) else np.concatenate(pieces)
        return Samples(**joined)


ARRAYS = ("frames", "actions", "task", "source", "seed", "episode", "step")  # in every shard
OPTIONAL = ("goal", "taken")  # in the shards of a data set whose manifest names them
NO_GOAL = (float("nan"),) * 3  # `goal` while the teacher searches


class DatasetWriter:
    """Appends samples to a data set directory, a shard at a time.

    `add()` buffers; `flush()` writes the buffer as a shard (call it at episode ends so shards hold whole
    episodes); `close()` flushes. With `resume=True` an existing data set is continued. With `goals` every
    sample carries the teacher's target (`add`'s `goal`), with `taken` the action performed (`add`'s
    `taken`), and the manifest says so.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        action_names: Sequence[str],
        frame_shape: Sequence[int],
        shard_size: int = 1000,
        resume: bool = False,
        world: dict[str, Any] | None = None,
        goals: bool = False,
        taken: bool = False,
    ) -> None:
        self.directory = Path(directory)
        self.shard_size = shard_size
        self.directory.mkdir(parents=True, exist_ok=True)
        manifest_path = self.directory / MANIFEST
        if manifest_path.exists():
            if not resume:
                raise DatasetError(f"{self.directory} already holds a data set; pass resume=True to continue it")
            self.manifest = read_manifest(self.directory)
            if list(self.manifest["action_names"]) != list(action_names):
                raise DatasetError(f"{self.directory} has actions {self.manifest['action_names']}, not {action_names}")
            if list(self.manifest["frame_shape"]) != list(frame_shape):
                raise DatasetError(f"{self.directory} has frames {self.manifest['frame_shape']}, not {frame_shape}")
            if world is not None and world_of(self.manifest) != world:
                raise DatasetError(
                    f"{self.directory} holds frames of world {world_of(self.manifest)}, the simulator is {world}: "
                    "collect into a new directory"
                )
            kept = (("goal", goals, "the teacher's targets"), ("taken", taken, "the actions performed"))
            for key, wanted, what in kept:
                if (has := bool(self.manifest.get(key))) != wanted:
                    raise DatasetError(f"{self.directory} {'holds' if has else 'lacks'} {what} ({key}): "
                                       f"continue it {'with' if has else 'without'} them")  # fmt: skip
            remove_leftovers(self.directory)  # half-written shards or manifests of a killed writer
            listed = {s["file"] for s in self.manifest["shards"]}
            for stray in self.directory.glob("shard-*.npz"):
                if stray.name not in listed:
                    stray.unlink()  # written by a killed writer after its last manifest
        else:
            self.manifest = {
                "format": FORMAT,
                "version": VERSION,
                "action_names": list(action_names),
                "frame_shape": list(frame_shape),
                "world": world or {"version": 1},
                "samples": 0,
                "shards": [],
            }
            if goals:
                self.manifest["goal"] = True
            if taken:
                self.manifest["taken"] = True
        self.goals, self.taken = goals, taken
        self._pending: dict[str, list[Any]] = {k: [] for k in Samples.__dataclass_fields__}

    @property
    def episodes(self) -> set[int]:
        """Episode ids already on disk."""
        return {e for shard in self.manifest["shards"] for e in shard["episodes"]}

    @property
    def samples(self) -> int:
        """Samples on disk."""
        return int(self.manifest["samples"])

    def add(
        self,
        frame: np.ndarray,
        action: int,
        *,
        task: str,
        source: str,
        seed: int,
        episode: int,
        step: int,
        goal: Sequence[float] | None = None,
        taken: int | None = None,
    ) -> None:
        """Buffer one sample; `goal` (distance, bearing, frames unseen; `NO_GOAL` while the teacher searches)
        is given if and only if the writer was made with `goals`, `taken` (the index of the action performed)
        if and only if it was made with `taken`."""
        if not isinstance(source, str) or not SOURCE_NAME.fullmatch(source):
            raise ValueError(f"source {source!r} is not a name of lowercase letters, digits and _ (such as "
                             f"{', '.join(SOURCES)})")  # fmt: skip
        if tuple(frame.shape) != tuple(self.manifest["frame_shape"]) or frame.dtype != np.uint8:
            raise ValueError(
                f"frame has shape {frame.shape} {frame.dtype}, expected {self.manifest['frame_shape']} uint8"
            )
        for name, value in (("action", action), ("taken", taken)):
            if value is not None and not 0 <= value < len(self.manifest["action_names"]):
                raise ValueError(f"{name} {value} is not an index into {self.manifest['action_names']}")
        if (goal is not None) != self.goals or (goal is not None and len(goal) != 3):
            wanted = "carry a goal of 3 numbers" if self.goals else "have no goal (it was made without goals)"
            raise ValueError(f"this data set's samples {wanted}, got {goal!r}")
        if (taken is not None) != self.taken:
            wanted = "record the action performed" if self.taken else "have no taken (it was made without them)"
            raise ValueError(f"this data set's samples {wanted}, got taken={taken!r}")
        self._pending["goal"].append(goal)
        self._pending["taken"].append(taken)
        for key, value in (("frames", frame), ("actions", action), ("task", task), ("source", source),
                           ("seed", seed), ("episode", episode), ("step", step)):  # fmt: skip
            self._pending[key].append(value)

    def flush(self) -> None:
        """Write what is buffered as one shard, then the manifest."""
        if not self._pending["actions"]:
            return
        p = self._pending
        arrays = {
            "frames": np.stack(p["frames"]).astype(np.uint8),
            "actions": np.asarray(p["actions"], dtype=np.uint8),
            "task": np.asarray(p["task"], dtype=np.str_),
            "source": np.asarray(p["source"], dtype=np.str_),
            "seed": np.asarray(p["seed"], dtype=np.int64),
            "episode": np.asarray(p["episode"], dtype=np.int64),
            "step": np.asarray(p["step"], dtype=np.int32),
        }
        if self.goals:
            arrays["goal"] = np.asarray(p["goal"], dtype=np.float32).reshape(-1, 3)
        if self.taken:
            arrays["taken"] = np.asarray(p["taken"], dtype=np.uint8)
        index = len(self.manifest["shards"])
        name = f"shard-{index:06d}.npz"
        data = npz_bytes(arrays)
        atomic_write(self.directory / name, data)
        self.manifest["shards"].append(
            {
                "file": name,
                "samples": len(arrays["actions"]),
                "sha256": hashlib.sha256(data).hexdigest(),
                "episodes": sorted({int(e) for e in arrays["episode"]}),
            }
        )
        self.manifest["samples"] += len(arrays["actions"])
        atomic_write(self.directory / MANIFEST, json.dumps(self.manifest, indent=1).encode())
        self._pending = {k: [] for k in Samples.__dataclass_fields__}

    def maybe_flush(self) -> None:
        """Flush if a shard's worth is buffered (call at episode ends)."""
        if len(self._pending["actions"]) >= self.shard_size:
            self.flush()

    def close(self) -> None:
        """Flush the rest."""
        self.flush()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def world_of(manifest: dict[str, Any]) -> dict[str, Any]:
    """The world a data set's frames came from (`{"version": 1}` for sets written before worlds were recorded)."""
    return manifest.get("world") or {"version": 1}


def same_world(manifests: Sequence[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """The one world of several data sets `(name, manifest)`; a clear `DatasetError` if they differ."""
    worlds = [(name, world_of(m)) for name, m in manifests]
    first_name, first = worlds[0]
    for name, world in worlds[1:]:
        if world != first:
            raise DatasetError(
                f"data sets of different worlds cannot be mixed: {first_name} is world {first}, {name} is {world}"
            )
    return first


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a data set, checked for format and version."""
    path = Path(directory) / MANIFEST
    if not path.exists():
        raise DatasetError(f"{directory} is not a data set: it has no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path} is not an ActiveNav data set manifest")
    if manifest.get("version") != VERSION:
        raise DatasetError(f"{path} has format version {manifest.get('version')}, this reader knows {VERSION}")
    return manifest


def iter_shards(directory: str | os.PathLike[str]) -> Iterator[Samples]:
    """Each shard of a data set, verified against the manifest."""
    manifest = read_manifest(directory)
    shape = tuple(manifest["frame_shape"])
    fields = ARRAYS + tuple(key for key in OPTIONAL if manifest.get(key))
    for entry in manifest["shards"]:
        path = Path(directory) / entry["file"]
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"shard {path} cannot be read: {exc.strerror}") from None
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise DatasetError(f"shard {path} is corrupt: its SHA-256 does not match the manifest")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                samples = Samples(**{k: npz[k] for k in fields})
        except (KeyError, ValueError, OSError) as exc:
            raise DatasetError(f"shard {path} is not a valid shard: {exc}") from None
        if (
            len(samples) != entry["samples"]
            or samples.frames.shape[1:] != shape
            or (samples.goal is not None and samples.goal.shape != (len(samples), 3))
            or (samples.taken is not None and samples.taken.shape != (len(samples),))
        ):
            extra = "".join(f" and {key} {getattr(samples, key).shape}" for key in OPTIONAL
                            if getattr(samples, key) is not None)  # fmt: skip
            raise DatasetError(
                f"shard {path} holds {samples.frames.shape}{extra}, the manifest says {entry['samples']} x {shape}"
            )
        yield samples


def load_dataset(directory: str | os.PathLike[str]) -> tuple[Samples, dict[str, Any]]:
    """All samples of a data set, and its manifest."""
    manifest = read_manifest(directory)
    parts = list(iter_shards(directory))
    if not parts:
        raise DatasetError(f"data set {directory} is empty")
    return Samples.concatenate(parts), manifest


def npz_bytes(arrays: dict[str, np.ndarray], level: int = 1) -> bytes:
    """`arrays` as the bytes of an `.npz` file (what `np.load` reads; no pickles), deflated at zlib `level`.

    `np.savez_compressed` deflates at level 6: ~33 MB/s of frames here, which made compression the collector's
    bottleneck (~1,000 frames/s at most). Level 1 runs ~110 MB/s for shards ~25 % larger (3.5x smaller than
    the raw frames instead of 4.4x)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level, allowZip64=True) as z:
        for name, array in arrays.items():
            with z.open(f"{name}.npy", "w", force_zip64=True) as entry:
                np.lib.format.write_array(entry, np.asanyarray(array), allow_pickle=False)
    return buffer.getvalue()
