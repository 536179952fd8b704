"""The on-disk data set format: round trip, atomic shards, resume, corruption named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from protocol.dataset import DatasetError, DatasetWriter, iter_shards, load_dataset, read_manifest

ACTIONS = ("forward", "backward", "turn_left", "turn_right")


def write(directory: Path, episodes: range, steps: int = 7, resume: bool = False, shard_size: int = 10) -> None:
    with DatasetWriter(directory, action_names=ACTIONS, frame_shape=(4, 5, 3), shard_size=shard_size,
                       resume=resume) as writer:  # fmt: skip
        for episode in episodes:
            for step in range(steps):
                frame = np.full((4, 5, 3), episode * 10 + step, dtype=np.uint8)
                writer.add(frame, step % 4, task="reach_flag", source="demo", seed=100 + episode, episode=episode,
                           step=step)  # fmt: skip
            writer.maybe_flush()


def test_round_trip(tmp_path: Path) -> None:
    write(tmp_path, range(5))
    samples, manifest = load_dataset(tmp_path)
    assert len(samples) == 35 == manifest["samples"]
    assert samples.frames.shape == (35, 4, 5, 3) and samples.frames.dtype == np.uint8
    assert list(samples.episode[:7]) == [0] * 7 and list(samples.step[:7]) == list(range(7))
    assert samples.task[0] == "reach_flag" and samples.source[0] == "demo" and samples.seed[8] == 101
    assert int(samples.frames[9, 0, 0, 0]) == 12
    # shards hold whole episodes
    assert all(len(set(s.episode)) == len(s.episode) // 7 for s in iter_shards(tmp_path))


def test_resume_continues_and_ignores_unlisted_shards(tmp_path: Path) -> None:
    write(tmp_path, range(3))
    stray = tmp_path / "shard-000099.npz"
    stray.write_bytes(b"half a shard from a killed writer")
    with pytest.raises(DatasetError, match="resume"):
        write(tmp_path, range(3, 4))
    write(tmp_path, range(3, 6), resume=True)
    assert not stray.exists()
    samples, _ = load_dataset(tmp_path)
    assert sorted(set(samples.episode.tolist())) == list(range(6))
    writer = DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True)
    assert writer.episodes == set(range(6)) and writer.samples == 42


def test_corrupt_or_missing_shards_are_named(tmp_path: Path) -> None:
    write(tmp_path, range(4))
    shard = tmp_path / read_manifest(tmp_path)["shards"][1]["file"]
    data = bytearray(shard.read_bytes())
    data[100] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=shard.name):
        load_dataset(tmp_path)
    shard.unlink()
    with pytest.raises(DatasetError, match=shard.name):
        load_dataset(tmp_path)


def test_not_a_data_set(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"no manifest\.json"):
        load_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(DatasetError, match="not an ActiveNav data set"):
        load_dataset(tmp_path)


def test_bad_samples_are_refused(tmp_path: Path) -> None:
    writer = DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3))
    with pytest.raises(ValueError, match="expected"):
        writer.add(np.zeros((4, 5, 4), np.uint8), 0, task="t", source="demo", seed=0, episode=0, step=0)
    with pytest.raises(ValueError, match="not an index"):
        writer.add(np.zeros((4, 5, 3), np.uint8), 9, task="t", source="demo", seed=0, episode=0, step=0)
    for source in ("Dream", "", "a b", "x" * 40, None):  # a strategy names its own source, but as a short name
        with pytest.raises(ValueError, match="source"):
            writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source=source, seed=0, episode=0, step=0)


def test_a_data_set_records_its_world_and_refuses_another_on_resume(tmp_path: Path) -> None:
    world = {"version": 2, "camera": {"eye_height": 0.4}}
    with DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), world=world) as writer:
        writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=0, step=0)
    assert read_manifest(tmp_path)["world"] == world
    DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True, world=world).close()
    with pytest.raises(DatasetError, match="holds frames of world"):
        DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True, world={"version": 3})


def test_a_data_set_of_teacher_targets_keeps_them_beside_every_sample(tmp_path: Path) -> None:
    from protocol.dataset import NO_GOAL, Samples

    goals = [(2.5, -0.25, 0.0), NO_GOAL, (7.0, 3.0, 12.0)]
    with DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), goals=True, shard_size=2) as writer:
        for step, goal in enumerate(goals):
            writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=step, step=0,
                       goal=goal)  # fmt: skip
            writer.maybe_flush()
        with pytest.raises(ValueError, match="carry a goal of 3 numbers"):
            writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=9, step=0)
    samples, manifest = load_dataset(tmp_path)
    assert manifest["goal"] is True and len(manifest["shards"]) == 2
    assert samples.goal is not None and samples.goal.dtype == np.float32
    np.testing.assert_array_equal(samples.goal, np.asarray(goals, np.float32))  # NaN rows compare equal
    kept = samples.take(np.array([True, False, True]))
    assert kept.goal is not None and len(kept) == 2 and kept.goal[1, 2] == 12.0
    mixed = Samples.concatenate([kept, Samples(**{k: getattr(kept, k) for k in ("frames", "actions", "task",
                                 "source", "seed", "episode", "step")})])  # fmt: skip
    assert len(mixed) == 4 and mixed.goal is None  # only where every part has them
    with pytest.raises(DatasetError, match="holds the teacher's targets"):
        DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True)
    plain = tmp_path / "plain"
    write(plain, range(1))
    assert load_dataset(plain)[0].goal is None and "goal" not in read_manifest(plain)
    with pytest.raises(DatasetError, match="lacks the teacher's targets"):
        DatasetWriter(plain, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True, goals=True)
    with (
        DatasetWriter(tmp_path / "p2", action_names=ACTIONS, frame_shape=(4, 5, 3)) as writer,
        pytest.raises(ValueError, match="have no goal"),
    ):
        writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=0, step=0, goal=NO_GOAL)


def test_a_data_set_can_record_the_actions_performed_beside_the_labels(tmp_path: Path) -> None:
    from protocol.dataset import Samples

    with DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), taken=True, shard_size=2) as writer:
        for step, (label, performed) in enumerate([(0, 0), (1, 2), (2, 1)]):
            writer.add(np.zeros((4, 5, 3), np.uint8), label, task="t", source="dagger", seed=0, episode=0,
                       step=step, taken=performed)  # fmt: skip
            writer.maybe_flush()
        with pytest.raises(ValueError, match="record the action performed"):
            writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=1, step=0)
        with pytest.raises(ValueError, match="taken 7 is not an index"):
            writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=1, step=0, taken=7)
    samples, manifest = load_dataset(tmp_path)
    assert manifest["taken"] is True and "goal" not in manifest and samples.goal is None
    assert samples.taken is not None and samples.taken.dtype == np.uint8
    assert samples.taken.tolist() == [0, 2, 1] and samples.actions.tolist() == [0, 1, 2]
    assert samples.take(np.array([2, 0])).taken.tolist() == [1, 0]  # type: ignore[union-attr]
    plain = tmp_path / "plain"
    write(plain, range(1))
    assert Samples.concatenate([samples, load_dataset(plain)[0]]).taken is None  # only where every part has them
    with pytest.raises(DatasetError, match="holds the actions performed"):
        DatasetWriter(tmp_path, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True)
    with pytest.raises(DatasetError, match="lacks the actions performed"):
        DatasetWriter(plain, action_names=ACTIONS, frame_shape=(4, 5, 3), resume=True, taken=True)
    with (
        DatasetWriter(tmp_path / "p2", action_names=ACTIONS, frame_shape=(4, 5, 3)) as writer,
        pytest.raises(ValueError, match="have no taken"),
    ):
        writer.add(np.zeros((4, 5, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=0, step=0, taken=0)


def test_shards_are_npz_files_deflated_at_level_one(tmp_path: Path) -> None:
    import io
    import zipfile

    from protocol.dataset import npz_bytes

    rng = np.random.default_rng(0)
    arrays = {"frames": rng.integers(0, 8, (6, 9, 12, 3), dtype=np.uint8), "task": np.asarray(["a", "bc"])}
    data = npz_bytes(arrays)
    with np.load(io.BytesIO(data), allow_pickle=False) as loaded:
        assert set(loaded.files) == {"frames", "task"}
        for name, array in arrays.items():
            np.testing.assert_array_equal(loaded[name], array)
            assert loaded[name].dtype == array.dtype
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
    assert len(data) < arrays["frames"].nbytes  # compressed
    assert npz_bytes(arrays, level=9) != data  # the level is the one asked for
    with pytest.raises(ValueError, match="pickle"):
        npz_bytes({"objects": np.asarray([{}, []], dtype=object)})
    # and a writer's shard is one
    write(tmp_path, range(2))
    shard = read_manifest(tmp_path)["shards"][0]["file"]
    with zipfile.ZipFile(tmp_path / shard) as z:
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
