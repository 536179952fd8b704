"""Training on small generated data sets: it learns, fine-tunes from --init, and never half-writes a model."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import activenav_research.networks  # noqa: F401  (the wing's networks: ablations trained here as the product's)
from prediction_server.modelfile import ModelSpec, load_model, save_model
from prediction_server.preprocess import luminance
from prediction_server.train import TrainConfig, train
from protocol.dataset import NO_GOAL, DatasetError, DatasetWriter, read_manifest

ACTIONS = ("forward", "backward", "turn_left", "turn_right")


def toy_dataset(directory: Path, episodes: int, seed: int, world: dict | None = None,
                actions: tuple[int, ...] = (0, 2, 3), searching: bool = False) -> None:  # fmt: skip
    """Separable frames: the bright region says the action (left half, right half, or a centre stripe), drawn
    from `actions`. With `searching` the data set records goals, every one `NO_GOAL` (the teacher searches)."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(directory, action_names=ACTIONS, frame_shape=(90, 120, 3), shard_size=64,
                       world=world, goals=searching) as writer:  # fmt: skip
        for episode in range(episodes):
            for step in range(12):
                action = int(rng.choice(actions))
                frame = rng.integers(0, 60, (90, 120, 3), dtype=np.uint8)
                region = {2: np.s_[:, :50], 3: np.s_[:, 70:], 0: np.s_[:, 50:70]}[action]
                frame[region] += 150
                writer.add(frame, action, task="toy", source="demo", seed=seed, episode=episode, step=step,
                           goal=NO_GOAL if searching else None)  # fmt: skip
            writer.maybe_flush()


@pytest.fixture(scope="module")
def toy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("toy")
    toy_dataset(root / "train", 30, seed=1)
    toy_dataset(root / "test", 8, seed=2)
    return root / "train", root / "test"


def test_training_learns_a_separable_toy_problem(toy: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "toy.safetensors"
    cfg = TrainConfig(data=[str(toy[0])], test=[str(toy[1])], network="small_cnn", out=str(out), epochs=4,
                      batch_size=32, seed=3, quiet=True)  # fmt: skip
    summary = train(cfg)
    history = summary["history"]
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    assert summary["test_error"] is not None and summary["test_error"] <= 0.05
    _, spec, version = load_model(out)
    assert spec.training["best_epoch"] == summary["best_epoch"] and version == summary["version"]
    assert spec.training["test_error"] == summary["test_error"]


def test_a_committee_with_dropout_learns_each_member_and_keeps_its_shape_when_fine_tuned(
    toy: tuple[Path, Path], tmp_path: Path
) -> None:
    out = tmp_path / "committee.safetensors"
    summary = train(TrainConfig(data=[str(toy[0])], test=[str(toy[1])], network="small_cnn", out=str(out), epochs=4,
                                batch_size=32, seed=3, quiet=True, heads=3, dropout=0.2))  # fmt: skip
    assert summary["test_error"] <= 0.1
    module, spec, _ = load_model(out)
    assert spec.hyperparameters == {"heads": 3, "dropout": 0.2}
    x = luminance(load_frames(toy[1])[0])
    module.eval()
    with torch.no_grad():
        members = module.members(module.hidden(x)).argmax(-1)
        acted = module(x).argmax(-1)  # the committee's mean policy, right on >= 90 % of the test frames
    assert all((members[:, k] == acted).float().mean() >= 0.9 for k in range(3))  # each head learnt it too
    weights = module.head[3].weight.view(3, -1, module.head[3].in_features)
    assert not torch.allclose(weights[0], weights[1])  # from their own draws, on their own halves
    again = tmp_path / "again.safetensors"
    train(TrainConfig(data=[str(toy[0])], out=str(again), init=str(out), epochs=1, quiet=True))
    assert load_model(again)[1].hyperparameters == spec.hyperparameters  # fine-tuning keeps the head
    with pytest.raises(ValueError, match="keeps its own"):
        train(TrainConfig(data=[str(toy[0])], out=str(again), init=str(out), epochs=1, quiet=True, heads=2))
    with pytest.raises(ValueError, match="dropout is a rate"):
        train(TrainConfig(data=[str(toy[0])], network="small_cnn", out=str(again), epochs=1, quiet=True, dropout=1.5))


def test_same_seed_same_weights(toy: tuple[Path, Path], tmp_path: Path) -> None:
    weights = []
    for name in ("a", "b"):
        cfg = TrainConfig(data=[str(toy[0])], network="small_cnn", out=str(tmp_path / f"{name}.safetensors"),
                          epochs=1, batch_size=32, seed=7, quiet=True, val_split=0.0)  # fmt: skip
        train(cfg)
        weights.append(load_model(tmp_path / f"{name}.safetensors")[0].state_dict())
    for key in weights[0]:
        torch.testing.assert_close(weights[0][key], weights[1][key], rtol=0, atol=0)


def test_init_starts_from_the_given_weights(toy: tuple[Path, Path], tmp_path: Path) -> None:
    first = tmp_path / "first.safetensors"
    train(TrainConfig(data=[str(toy[0])], network="small_cnn", out=str(first), epochs=1, quiet=True))
    second = tmp_path / "second.safetensors"
    summary = train(TrainConfig(data=[str(toy[0])], out=str(second), init=str(first), epochs=1, lr=0.0,
                                optimizer="sgd", quiet=True))  # fmt: skip
    a, _, version = load_model(first)
    b, spec, _ = load_model(second)
    for key, value in a.state_dict().items():
        torch.testing.assert_close(b.state_dict()[key], value)  # lr 0: nothing moved from the init
    assert spec.network == "small_cnn" and summary["init"]["version"] == version


def test_a_frame_network_learns_mirrored_frames_and_takes_an_encoder_alone(toy: tuple[Path, Path],
                                                                         tmp_path: Path) -> None:  # fmt: skip
    toy_dataset(tmp_path / "left", 40, seed=5, actions=(0, 2))  # bright on the left or centre: no right turn
    toy_dataset(tmp_path / "right", 8, seed=6, actions=(3,))  # bright on the right: turn_right
    common = {"data": [str(tmp_path / "left")], "test": [str(tmp_path / "right")], "network": "small_cnn",
              "epochs": 4, "batch_size": 32, "seed": 3, "quiet": True}  # fmt: skip
    plain = train(TrainConfig(out=str(tmp_path / "plain.st"), **common))  # type: ignore[arg-type]
    mirrored = train(TrainConfig(out=str(tmp_path / "mirror.st"), mirror=True, **common))  # type: ignore[arg-type]
    assert plain["test_error"] == 1.0  # it never saw a right turn
    assert mirrored["test_error"] <= 0.1  # the mirror of a left half is a right half
    assert mirrored["mirror"] and not plain["mirror"] and mirrored["val_samples"] == plain["val_samples"]
    toy_dataset(tmp_path / "search", 40, seed=5, actions=(0, 2), searching=True)  # the same, the teacher searching
    searched = train(TrainConfig(**{**common, "data": [str(tmp_path / "search")], "out": str(tmp_path / "s.st"),
                                    "mirror": True}))  # fmt: skip
    assert searched["test_error"] == 1.0  # its search frames are never mirrored: a left spin stays a left spin

    # --encoder-only: the encoder of --init (here the mirrored one), a new output layer, every weight trained
    taken = train(TrainConfig(**{**common, "out": str(tmp_path / "taken.st"), "init": str(tmp_path / "mirror.st"),
                                 "encoder_only": True, "lr": 0.0, "optimizer": "sgd", "epochs": 1}))  # fmt: skip
    source, new = load_model(tmp_path / "mirror.st")[0].state_dict(), load_model(tmp_path / "taken.st")[0].state_dict()
    for key, value in source.items():
        same = torch.equal(new[key], value)
        assert same == key.startswith(("features.", "head.1.")), key  # lr 0: the encoder as taken, the rest new
    assert taken["init"]["taken"] == "encoder"
    refused = {**common, "out": str(tmp_path / "x.st"), "init": str(tmp_path / "mirror.st"), "encoder_only": True}
    with pytest.raises(ValueError, match="give both"):
        train(TrainConfig(**{**refused, "network": ""}))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no encoder"):
        train(TrainConfig(**{**refused, "network": "paper_cnn"}))  # type: ignore[arg-type]
    assert not (tmp_path / "x.st").exists()


def test_a_killed_training_leaves_no_half_written_model(toy: tuple[Path, Path], tmp_path: Path) -> None:
    out = tmp_path / "killed.safetensors"
    proc = subprocess.Popen(
        [sys.executable, "-m", "prediction_server.cli", "train", "--data", str(toy[0]), "--network", "small_cnn",
         "--out", str(out), "--epochs", "200", "--batch-size", "16"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    assert proc.stdout is not None
    first = json.loads(proc.stdout.readline())
    assert first["epoch"] == 1
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    _, spec, _ = load_model(out)  # whatever epoch it reached, the file is whole
    assert spec.training["epochs"] >= 1


WORLD_2 = {"version": 2, "camera": {"eye_height": 0.4}}


def test_training_refuses_to_mix_worlds_and_records_the_world(toy: tuple[Path, Path], tmp_path: Path) -> None:
    toy_dataset(tmp_path / "v2", 4, seed=5, world=WORLD_2)
    mixed = TrainConfig(data=[str(toy[0]), str(tmp_path / "v2")], network="small_cnn", out=str(tmp_path / "m"),
                        epochs=1, quiet=True)  # fmt: skip
    with pytest.raises(DatasetError, match="different worlds"):
        train(mixed)
    with pytest.raises(DatasetError, match="different worlds"):  # the test set too
        train(TrainConfig(data=[str(tmp_path / "v2")], test=[str(toy[1])], network="small_cnn",
                          out=str(tmp_path / "m"), epochs=1, quiet=True))  # fmt: skip
    out = tmp_path / "v2.safetensors"
    train(TrainConfig(data=[str(tmp_path / "v2")], network="small_cnn", out=str(out), epochs=1, quiet=True))
    assert load_model(out)[1].world == WORLD_2
    # fine-tuning a model of one world on data of another is refused
    with pytest.raises(DatasetError, match="was trained on world"):
        train(TrainConfig(data=[str(toy[0])], init=str(out), out=str(tmp_path / "x"), epochs=1, quiet=True))
    assert not (tmp_path / "m").exists() and not (tmp_path / "x").exists()


def test_tensorboard_events_hold_every_epoch(toy: tuple[Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    board = tmp_path / "board"
    cfg = TrainConfig(data=[str(toy[0])], test=[str(toy[1])], network="small_cnn", out=str(tmp_path / "m.safetensors"),
                      epochs=2, batch_size=32, seed=3, quiet=True, tensorboard=str(board))  # fmt: skip
    summary = train(cfg)
    events = EventAccumulator(str(board))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"train/loss", "val/error", "test/error", "train/samples_per_s", "train/learning_rate"} <= tags
    losses = events.Scalars("train/loss")
    assert [round(e.value, 4) for e in losses] == [round(r["train_loss"], 4) for r in summary["history"]]
    steps = [e.step for e in losses]
    assert steps == sorted(steps) and len(set(steps)) == 2  # one point per epoch, at its optimizer step
    assert events.Scalars("test/error")[-1].value == pytest.approx(summary["history"][-1]["test_error"], abs=1e-6)


@pytest.mark.timeout(120)
def test_two_processes_under_torchrun_train_the_model_one_process_trains(
    toy: tuple[Path, Path], tmp_path: Path
) -> None:
    """DDP on CPU (gloo): each rank takes half of every batch and the gradients are averaged, so the model is
    the single process's, up to float rounding."""
    common = ["train", "--data", str(toy[0]), "--test", str(toy[1]), "--network", "small_cnn", "--epochs", "2",
              "--batch-size", "32", "--precision", "fp32", "--quiet", "--threads", "1", "--seed", "3"]  # fmt: skip
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
                          "prediction_server.cli", *common, "--out", str(tmp_path / "two.safetensors")],
                         capture_output=True, text=True, timeout=100)  # fmt: skip
    assert two.returncode == 0, two.stderr[-2000:]
    reports = [line for line in two.stdout.splitlines() if line.startswith("{")]
    assert len(reports) == 1  # rank 0 alone reports
    one = subprocess.run([sys.executable, "-m", "prediction_server.cli", *common, "--out",
                          str(tmp_path / "one.safetensors")], capture_output=True, text=True, timeout=100)  # fmt: skip
    assert one.returncode == 0, one.stderr[-2000:]
    single, _, _ = load_model(tmp_path / "one.safetensors")
    double, spec, _ = load_model(tmp_path / "two.safetensors")
    assert spec.training["processes"] == 2
    for (name, a), b in zip(single.state_dict().items(), double.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-3, msg=f"{name} differs between 1 and 2 processes")


CUE_BEARING = {0: 0.0, 2: 0.9, 3: -0.9}  # a cue's target: ahead, to the left, to the right (radians)


def cue_dataset(
    directory: Path,
    episodes: int,
    seed: int,
    steps: int = 12,
    every: int = 1,
    goals: bool = False,
    searching: int | None = None,
    actions: tuple[int, ...] = (0, 2, 3),
) -> None:
    """Only a round's first frame shows the action (toy_dataset's bright region); the later frames are noise
    with the same label: a frame network can only guess them, a network with a memory can know them. `every`
    > 1 stores only every so many steps (not whole rounds). With `goals` each frame carries a teacher target
    whose bearing the cue gives (`CUE_BEARING`), in view at the first frame only, 1 m nearer each step; the
    rounds whose action is `searching` carry none (`NO_GOAL`: the teacher searches). Each round's action is
    drawn from `actions`."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(directory, action_names=ACTIONS, frame_shape=(90, 120, 3), shard_size=64,
                       goals=goals) as writer:  # fmt: skip
        for episode in range(episodes):
            action = int(rng.choice(actions))
            for step in range(0, steps, every):
                frame = rng.integers(0, 60, (90, 120, 3), dtype=np.uint8)
                if step == 0:
                    frame[{2: np.s_[:, :50], 3: np.s_[:, 70:], 0: np.s_[:, 50:70]}[action]] += 150
                goal = (12.0 - step, CUE_BEARING[action], float(step)) if goals else None
                if goals and action == searching:
                    goal = NO_GOAL
                writer.add(frame, action, task="toy", source="demo", seed=seed, episode=episode, step=step, goal=goal)
            writer.maybe_flush()


@pytest.fixture(scope="module")
def cue(toy: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """An encoder (paper_cnn trained on the toy problem), and cue training and test sets."""
    root = tmp_path_factory.mktemp("cue")
    encoder = root / "encoder.safetensors"
    train(TrainConfig(data=[str(toy[0])], network="paper_cnn", out=str(encoder), epochs=3, batch_size=32, seed=0,
                      quiet=True))  # fmt: skip
    cue_dataset(root / "train", 60, seed=3)
    cue_dataset(root / "test", 20, seed=4)
    return encoder, root / "train", root / "test"


def test_a_recurrent_network_learns_what_only_an_earlier_frame_showed(cue: tuple[Path, Path, Path],
                                                                      tmp_path: Path) -> None:  # fmt: skip
    encoder, data, test = cue
    out = tmp_path / "gru.safetensors"
    summary = train(TrainConfig(data=[str(data)], test=[str(test)], network="paper_gru", init=str(encoder),
                                out=str(out), epochs=12, batch_size=8, lr=3e-3, seed=0, quiet=True))  # fmt: skip
    # (11 of 12 frames say nothing: without its memory the same network guesses them, >= 40 % wrong, the control
    # test_without_its_memory_the_same_network_guesses measures)
    assert summary["test_error"] <= 0.05 and summary["rounds"] == 54 and summary["init"]["frozen"] == "encoder"
    gru, spec, _ = load_model(out)
    source, _, _ = load_model(encoder)
    for key, value in source.state_dict().items():  # the encoder stayed as --init gave it
        if key.startswith(("features.", "head.1.")):
            torch.testing.assert_close(gru.state_dict()[key], value, rtol=0, atol=0)
    assert spec.network == "paper_gru" and spec.training["test_error"] == summary["test_error"]
    # served one frame at a time with its state, the model answers as it did over the whole rounds in training
    from prediction_server.inference import Model

    model = Model.from_file(out, "fp32")
    samples = sorted(zip(*load_frames(test), strict=True), key=lambda s: (s[2], s[3]))[:12]  # round 0, in order
    served, state = served_round(model, np.stack([s[0] for s in samples]))
    wrong = sum(a != ACTIONS[s[1]] for a, s in zip(served, samples, strict=True))
    assert state is not None and state.shape == (1, 128) and wrong <= 1


def test_the_memorys_size_is_chosen_recorded_and_kept_when_training_goes_on(cue: tuple[Path, Path, Path],
                                                                            tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.inference import Model

    encoder, data, test = cue
    out = tmp_path / "m32.safetensors"
    summary = train(TrainConfig(data=[str(data)], test=[str(test)], network="paper_gru", init=str(encoder),
                                memory=32, out=str(out), epochs=12, batch_size=8, lr=3e-3, seed=0,
                                quiet=True))  # fmt: skip
    assert summary["test_error"] <= 0.1  # 32 units hold the cue (a frame network guesses: >= 0.4)
    gru, spec, _ = load_model(out)
    assert spec.hyperparameters == {"memory": 32} and gru.gru.hidden_size == 32
    samples = sorted(zip(*load_frames(test), strict=True), key=lambda s: (s[2], s[3]))[:12]
    _, state = served_round(Model.from_file(out, "fp32"), np.stack([s[0] for s in samples]))
    assert state is not None and state.shape == (1, 32)
    common = {"data": [str(data)], "epochs": 1, "batch_size": 8, "quiet": True}
    with pytest.raises(ValueError, match=r"of memory 32, this training's has 128: set memory = 32"):
        train(TrainConfig(init=str(out), out=str(tmp_path / "a.st"), **common))  # type: ignore[arg-type]
    again = train(TrainConfig(init=str(out), memory=32, out=str(tmp_path / "b.st"), **common))  # type: ignore[arg-type]
    assert again["init"]["taken"] == "all"
    with pytest.raises(ValueError, match="at least 1, got 0"):
        train(TrainConfig(network="paper_gru", init=str(encoder), memory=0, out=str(tmp_path / "c.st"), **common))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="memory is for a recurrent network; paper_cnn has no memory"):
        train(TrainConfig(init=str(encoder), memory=64, out=str(tmp_path / "d.st"), **common))  # type: ignore[arg-type]
    assert not any((tmp_path / name).exists() for name in ("a.st", "c.st", "d.st"))


def test_code_dropout_drops_codes_in_training_only_each_from_the_seed(cue: tuple[Path, Path, Path],
                                                                      tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.train_recurrent import encode_rounds, sequence_error

    encoder, data, test = cue
    common = {"data": [str(data)], "test": [str(test)], "network": "paper_gru", "init": str(encoder), "epochs": 12,
              "batch_size": 8, "lr": 3e-3, "seed": 0, "precision": "fp32", "code_cache": str(tmp_path / "codes"),
              "quiet": True}  # fmt: skip
    learnt = train(TrainConfig(out=str(tmp_path / "a.st"), code_dropout=0.3, **common))  # type: ignore[arg-type]
    assert learnt["test_error"] <= 0.1 and learnt["config"]["code_dropout"] == 0.3  # the cue is still learnt
    short = {**common, "epochs": 2}
    summaries = {name: train(TrainConfig(out=str(tmp_path / f"{name}.st"), code_dropout=p, **short))  # type: ignore[arg-type]
                 for name, p in (("b", 0.3), ("c", 0.3), ("plain", 0.0))}  # fmt: skip
    weights = [dict(load_model(tmp_path / f"{n}.st")[0].state_dict()) for n in ("b", "c", "plain")]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])  # the same seed, the same drops
    assert not all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0])  # codes were dropped
    # the recorded test error is the saved model's on whole codes: the errors drop nothing (after 2 epochs the
    # model still errs, so a dropped code would show)
    b, spec, _ = load_model(tmp_path / "b.st")
    rounds = encode_rounds([str(test)], b, spec, "fp32", torch.device("cpu"))
    recorded = summaries["b"]["test_error"]
    assert recorded > 0 and sequence_error(b, rounds)[0] == pytest.approx(recorded, abs=1e-5)
    once = {"data": [str(data)], "epochs": 1, "batch_size": 8, "quiet": True}
    with pytest.raises(ValueError, match=r"code_dropout is a probability in \[0, 1\), got 1.0"):
        train(TrainConfig(network="paper_gru", init=str(encoder), code_dropout=1.0, out=str(tmp_path / "x.st"), **once))  # type: ignore[arg-type]
    with pytest.raises(
        ValueError, match="code_dropout: recipe fields only the recurrent trainer reads; paper_cnn has no memory"
    ):
        train(TrainConfig(code_dropout=0.2, out=str(tmp_path / "y.st"), **once))  # type: ignore[arg-type]
    assert not any((tmp_path / name).exists() for name in ("x.st", "y.st"))


def test_without_its_memory_the_same_network_guesses(cue: tuple[Path, Path, Path], tmp_path: Path) -> None:
    # paper_gru's layers and training, the GRU from zeros at every frame: what the memory adds, separated
    encoder, data, test = cue
    blank = tmp_path / "nomemory.safetensors"
    control = train(TrainConfig(data=[str(data)], test=[str(test)], network="paper_gru_nomemory", init=str(encoder),
                                out=str(blank), epochs=12, batch_size=8, lr=3e-3, seed=0, quiet=True))  # fmt: skip
    assert control["test_error"] >= 0.4 and control["rounds"] == 54 and control["init"]["taken"] == "encoder"
    # served as a frame network: no state in or out, the answers of the layers it trained
    from prediction_server.inference import Model

    samples = sorted(zip(*load_frames(test), strict=True), key=lambda s: (s[2], s[3]))[:12]  # round 0, in order
    stateless = Model.from_file(blank, "fp32")
    assert stateless.state_size == 0 and stateless.info()["state_size"] == 0
    assert stateless.info()["state_feeds_argmax"] is False
    frames = np.stack([frame for frame, *_ in samples])
    prediction = stateless.predict(frames)
    assert prediction.state is None and len(prediction.actions) == 12
    net, _, _ = load_model(blank)
    with torch.no_grad():
        codes = net.encode(stateless.preprocess(frames))
        want = net.sequence(codes[None])[0][0]  # the 12 frames as one round: each from zeros all the same
    torch.testing.assert_close(stateless.logits(frames)[0], want, rtol=1e-4, atol=1e-5)


def test_an_ensemble_of_memories_learns_each_on_its_own_loss_and_acts_by_their_mean(
    cue: tuple[Path, Path, Path], toy: tuple[Path, Path], tmp_path: Path
) -> None:
    from prediction_server.inference import Model
    from prediction_server.networks import build_network
    from prediction_server.train_recurrent import member_losses

    _, data, test = cue
    encoder = tmp_path / "rgb.safetensors"
    train(TrainConfig(data=[str(toy[0])], network="rgb_cnn", out=str(encoder), epochs=2, batch_size=32, seed=0,
                      quiet=True))  # fmt: skip
    out = tmp_path / "x3.safetensors"
    summary = train(TrainConfig(data=[str(data)], test=[str(test)], network="rgb_gru_x3", init=str(encoder),
                                out=str(out), epochs=12, batch_size=8, lr=3e-3, seed=0, quiet=True))  # fmt: skip
    assert summary["test_error"] <= 0.05 and summary["init"]["taken"] == "encoder"
    net, spec, _ = load_model(out)
    assert spec.network == "rgb_gru_x3" and net.state_size == 3 * 128
    weights = net.state_dict()
    assert not torch.equal(weights["members.0.gru.weight_hh_l0"], weights["members.1.gru.weight_hh_l0"])
    # each member is an rgb_gru of the same encoder; the ensemble's policy is their mean, its state theirs
    members = []
    for k in range(3):
        single = build_network("rgb_gru")
        own = {name.removeprefix(f"members.{k}."): w for name, w in weights.items() if name.startswith(f"members.{k}.")}
        single.load_state_dict({**{n: w for n, w in weights.items() if n.startswith(("features.", "head."))}, **own})
        members.append(single.eval())
    round_0 = sorted(zip(*load_frames(test), strict=True), key=lambda s: (s[2], s[3]))[:12]
    frames, labels = np.stack([s[0] for s in round_0]), np.array([s[1] for s in round_0])
    model = Model.from_file(out, "fp32")
    with torch.no_grad():
        codes = net.encode(model.preprocess(frames))[None]
        logits, state = net.sequence(codes)
        alone = [m.sequence(codes) for m in members]
    mean = torch.stack([torch.softmax(z, dim=-1) for z, _ in alone]).mean(0)
    torch.testing.assert_close(torch.softmax(logits, dim=-1), mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state, torch.cat([h for _, h in alone], dim=-1), rtol=0, atol=0)
    # served one frame at a time, its state carried, it answers as over the whole round
    served, h = served_round(model, frames)
    assert h is not None and h.shape == (1, 384)
    assert served == [spec.action_names[i] for i in logits[0].argmax(-1).tolist()]
    # each member learns on its own loss: member 1's gradient is its own cross-entropy's, not the mean policy's
    x, y = codes, torch.tensor([[spec.action_names.index(ACTIONS[a]) for a in labels]])
    net.train()
    net.zero_grad()
    sum(member_losses(net, x, y)[0]).backward()
    got = net.members[1].out.weight.grad.clone()
    net.zero_grad()
    own = net.member_logits(x)[0][1]
    torch.nn.functional.cross_entropy(own.reshape(-1, 3), y.reshape(-1)).backward()
    torch.testing.assert_close(got, net.members[1].out.weight.grad, rtol=0, atol=0)
    # another recurrent model of the same encoder gives it its encoder (a trained rgb_gru: member 0 alone)
    one = tmp_path / "one.safetensors"
    save_model(one, members[0], ModelSpec("rgb_gru", world=spec.world))
    again = train(TrainConfig(data=[str(data)], network="rgb_gru_x3", init=str(one), out=str(tmp_path / "y.st"),
                              epochs=1, batch_size=8, seed=1, quiet=True))  # fmt: skip
    assert again["init"]["taken"] == "encoder"
    for key, value in load_model(tmp_path / "y.st")[0].state_dict().items():
        if key.startswith(("features.", "head.")):
            torch.testing.assert_close(value, weights[key], rtol=0, atol=0)


def served_round(model: Any, frames: np.ndarray) -> tuple[list[str], np.ndarray | None]:
    """`model` (an `inference.Model`) answers a round's frames one at a time, each with the state the one
    before left (none at the first): its actions, and the state after the last."""
    state, actions = None, []
    for frame in frames:
        prediction = model.predict(frame[None], state)
        state = prediction.state
        actions.append(prediction.actions[0])
    return actions, state


def assert_served_as_played(path: Path, frames: np.ndarray) -> None:
    """The fp32 model at `path`, served a frame at a time (`served_round`), answers as its network plays the
    frames as one round: the same actions, and the same state after the last."""
    from prediction_server.inference import Model

    net, spec, _ = load_model(path)
    model = Model.from_file(path, "fp32")
    served, state = served_round(model, frames)
    with torch.no_grad():
        played, _, end = net.member_outputs(net.encode(model.preprocess(frames))[None])
    assert served == [spec.action_names[i] for i in played[0][0].argmax(-1).tolist()]
    torch.testing.assert_close(torch.as_tensor(state), end, rtol=1e-4, atol=1e-5)


def load_frames(directory: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frames, actions, episodes and steps of a data set."""
    from protocol.dataset import load_dataset

    samples, _ = load_dataset(directory)
    return samples.frames, samples.actions, samples.episode, samples.step


def test_a_recurrent_network_wants_whole_rounds_and_an_encoder(cue: tuple[Path, Path, Path], toy: tuple[Path, Path],
                                                               tmp_path: Path) -> None:  # fmt: skip
    encoder, data, _ = cue
    cue_dataset(tmp_path / "sparse", 4, seed=5, every=3)
    out = str(tmp_path / "gru.safetensors")
    with pytest.raises(DatasetError, match=r"not steps 0\.\.3: a recurrent network trains on whole rounds"):
        train(TrainConfig(data=[str(tmp_path / "sparse")], network="paper_gru", init=str(encoder), out=out,
                          epochs=1, quiet=True))  # fmt: skip
    with pytest.raises(ValueError, match="takes its encoder from --init"):
        train(TrainConfig(data=[str(data)], network="paper_gru", out=out, epochs=1, quiet=True))
    small = tmp_path / "small.safetensors"
    train(TrainConfig(data=[str(toy[0])], network="small_cnn", out=str(small), epochs=1, quiet=True))
    with pytest.raises(ValueError, match="has no encoder of paper_gru's layers"):
        train(TrainConfig(data=[str(data)], network="paper_gru", init=str(small), out=out, epochs=1, quiet=True))
    with pytest.raises(ValueError, match="wants an encoder on rgb frames"):
        train(TrainConfig(data=[str(data)], network="rgb_gru", init=str(encoder), out=out, epochs=1, quiet=True))
    assert not Path(out).exists()


def test_the_auxiliary_target_teaches_the_memory_where_a_target_out_of_view_is(
    cue: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    from prediction_server.networks import build_network
    from prediction_server.train_recurrent import aux_heads, member_losses

    encoder, data, test = cue
    cue_dataset(tmp_path / "goals", 60, seed=3, goals=True)  # the cue set's frames, with where the target is
    out = tmp_path / "aux.safetensors"
    summary = train(TrainConfig(data=[str(tmp_path / "goals")], test=[str(test)], network="paper_gru", out=str(out),
                                init=str(encoder), epochs=8, batch_size=8, lr=3e-3, seed=0, aux_goal=1.0,
                                quiet=True))  # fmt: skip
    rows = summary["history"]
    assert summary["test_error"] <= 0.05 and summary["aux_goal"]["saved"] is False
    assert rows[-1]["aux_loss"] < rows[0]["aux_loss"] / 4
    # the bearing is read from the memory alone, 1 to 11 frames after the cue: "ahead" every time is 34 deg off
    assert rows[-1]["val_bearing_deg"] < 12
    plain = build_network("paper_gru")
    net, spec, _ = load_model(out)
    assert net.state_dict().keys() == plain.state_dict().keys()  # the auxiliary layer is not in the model
    assert spec.training["config"]["aux_goal"] == 1.0
    # its loss reaches the memory: the GRU's gradient differs with and without it
    x, y = torch.randn(2, 5, 500), torch.tensor([[0, 2, 2, 0, 1]] * 2)
    g = torch.tensor(np.tile([[0.5, 0.8, 1.0]], (2, 5, 1)), dtype=torch.float32)
    heads = aux_heads(plain)
    grads = []
    for weight in (0.0, 1.0):
        plain.zero_grad()
        losses, aux = member_losses(plain, x, y, g, heads, weight)
        sum(losses).backward()
        grads.append(plain.gru.weight_hh_l0.grad.clone())
        assert aux > 0
    assert not torch.allclose(grads[0], grads[1])
    # a recurrent model of the same network gives only its encoder when asked
    again = train(TrainConfig(data=[str(tmp_path / "goals")], network="paper_gru", init=str(out), encoder_only=True,
                              out=str(tmp_path / "fresh.safetensors"), epochs=1, batch_size=8, quiet=True))  # fmt: skip
    assert again["init"]["taken"] == "encoder"
    with pytest.raises(DatasetError, match="collect it with --goal"):
        train(TrainConfig(data=[str(data)], network="paper_gru", init=str(encoder), aux_goal=1.0,
                          out=str(tmp_path / "x.safetensors"), epochs=1, quiet=True))  # fmt: skip
    with pytest.raises(
        ValueError, match="aux_goal: recipe fields only the recurrent trainer reads; paper_cnn has no memory"
    ):
        train(TrainConfig(data=[str(tmp_path / "goals")], network="paper_cnn", aux_goal=1.0,
                          out=str(tmp_path / "x.safetensors"), epochs=1, quiet=True))  # fmt: skip
    with pytest.raises(ValueError, match="weight >= 0 for a network with a memory"):
        train(TrainConfig(data=[str(tmp_path / "goals")], network="paper_gru_nomemory", init=str(encoder),
                          aux_goal=1.0, out=str(tmp_path / "x.safetensors"), epochs=1, quiet=True))  # fmt: skip


def test_the_frames_whose_target_is_out_of_view_can_count_more(cue: tuple[Path, Path, Path],
                                                                tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.networks import build_network
    from prediction_server.train_recurrent import member_losses

    torch.manual_seed(0)
    net = build_network("paper_gru")
    x, y = torch.randn(2, 6, 500), torch.tensor([[0, 2, -100, 0, 1, 2], [1, 1, 0, 2, -100, -100]])
    (plain,), _ = member_losses(net, x, y)
    (ones,), _ = member_losses(net, x, y, frame_weights=torch.ones(2, 6))
    torch.testing.assert_close(ones, plain)
    w = torch.tensor([[5.0, 1, 9, 1, 5, 5], [1, 5, 1, 1, 7, 3]])  # the weights of unlabelled frames count nowhere
    (weighted,), _ = member_losses(net, x, y, frame_weights=w)
    logits, _ = net.sequence(x)
    keep = y >= 0
    each = torch.nn.functional.cross_entropy(logits[keep], y[keep], reduction="none")
    torch.testing.assert_close(weighted, (each * w[keep]).sum() / w[keep].sum())
    assert not torch.allclose(weighted, plain)

    encoder, data, _ = cue
    cue_dataset(tmp_path / "goals", 20, seed=3, goals=True)  # frame 0 shows the target, frames 1..11 do not
    common = {"data": [str(tmp_path / "goals")], "network": "paper_gru", "init": str(encoder), "epochs": 2,
              "batch_size": 8, "seed": 0, "quiet": True}  # fmt: skip
    runs = [train(TrainConfig(out=str(tmp_path / f"w{w}.st"), unseen_weight=w, **common)) for w in (1.0, 5.0)]  # type: ignore[arg-type]
    # the error where the target is out of view is reported where the goals are read
    assert all(0 <= row["val_unseen_error"] <= 1 for row in runs[1]["history"])
    assert "val_unseen_error" not in runs[0]["history"][0]
    assert runs[0]["history"][0]["train_loss"] != runs[1]["history"][0]["train_loss"]
    assert load_model(tmp_path / "w5.0.st")[1].training["config"]["unseen_weight"] == 5.0
    with pytest.raises(DatasetError, match="dagger_search_weight read: collect it with --goal"):
        train(TrainConfig(data=[str(data)], network="paper_gru", init=str(encoder), unseen_weight=5.0,
                          out=str(tmp_path / "x.st"), epochs=1, quiet=True))  # fmt: skip
    with pytest.raises(ValueError, match="is a weight > 0"):
        train(TrainConfig(out=str(tmp_path / "x.st"), **{**common, "epochs": 1}, unseen_weight=0.0))  # type: ignore[arg-type]
    with pytest.raises(
        ValueError, match="unseen_weight: recipe fields only the recurrent trainer reads; paper_cnn has no memory"
    ):
        train(TrainConfig(data=[str(tmp_path / "goals")], network="paper_cnn", unseen_weight=5.0,
                          out=str(tmp_path / "x.st"), epochs=1, quiet=True))  # fmt: skip
    assert not (tmp_path / "x.st").exists()


def test_the_teachers_search_in_dagger_rounds_can_count_less(cue: tuple[Path, Path, Path], tmp_path: Path) -> None:
    from prediction_server.train_recurrent import Rounds, frame_weights

    nan, seen, away = (np.nan, np.nan, np.nan), (2.0, 0.1, 0.0), (2.0, 0.1, 4.0)  # searching, in view, unseen
    goals = [np.array(rows, np.float32) for rows in ([nan, seen, away], [nan, away], [seen, nan, nan, away])]
    rounds = Rounds([np.zeros((len(g), 2), np.float16) for g in goals], [np.zeros(len(g), np.int64) for g in goals],
                    [(0, i) for i in range(3)], goals=goals, driven=[True, False, True])  # fmt: skip
    index = np.array([0, 1, 2])
    assert frame_weights(rounds, index, 4, 1.0, 1.0) is None  # every frame alike
    weights = frame_weights(rounds, index, 4, 5.0, 0.0)
    assert weights is not None and weights.tolist() == [[0, 1, 5, 1], [1, 5, 1, 1], [1, 0, 0, 5]]  # 1: teacher-driven
    assert frame_weights(rounds, np.array([2, 1]), 4, 1.0, 0.5).tolist() == [[1, 0.5, 0.5, 1], [1, 1, 1, 1]]  # type: ignore[union-attr]

    encoder, _, _ = cue
    rng = np.random.default_rng(3)
    with DatasetWriter(tmp_path / "d", action_names=ACTIONS, frame_shape=(90, 120, 3), goals=True, taken=True) as w:
        for episode in range(8):  # rounds the network drove: the teacher searches on odd frames
            for step in range(12):
                w.add(rng.integers(0, 60, (90, 120, 3), dtype=np.uint8), int(rng.choice([0, 2, 3])), task="toy",
                      source="dagger", seed=3, episode=episode, step=step, taken=int(rng.choice([0, 2, 3])),
                      goal=nan if step % 2 else seen)  # fmt: skip
            w.maybe_flush()
    common = {"data": [str(tmp_path / "d")], "network": "paper_gru", "init": str(encoder), "epochs": 1,
              "batch_size": 4, "seed": 0, "quiet": True}  # fmt: skip
    runs = [train(TrainConfig(out=str(tmp_path / f"s{w}.st"), dagger_search_weight=w, **common)) for w in (1.0, 0.0)]  # type: ignore[arg-type]
    assert runs[0]["history"][0]["train_loss"] != runs[1]["history"][0]["train_loss"]
    assert load_model(tmp_path / "s0.0.st")[1].training["config"]["dagger_search_weight"] == 0.0
    with pytest.raises(ValueError, match="dagger_search_weight is a weight >= 0"):
        train(TrainConfig(out=str(tmp_path / "x.st"), dagger_search_weight=-1.0, **common))  # type: ignore[arg-type]
    assert not (tmp_path / "x.st").exists()


def test_the_teachers_turns_towards_a_target_in_view_can_count_more(cue: tuple[Path, Path, Path],
                                                                    tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.train_recurrent import Rounds, frame_weights

    nan, seen, away = (np.nan, np.nan, np.nan), (2.0, 0.1, 0.0), (2.0, 0.1, 4.0)  # searching, in view, unseen
    goals = [np.array(rows, np.float32) for rows in ([seen, seen, away, nan], [nan, seen, seen], [away, nan])]
    labels = [np.array(y, np.int64) for y in ([0, 2, 1, 1], [0, 1, -100], [0, 1])]  # turn_left, turn_right, forward
    rounds = Rounds([np.zeros((len(g), 2), np.float16) for g in goals], labels, [(0, i) for i in range(3)],
                    goals=goals, driven=[False, True, False])  # fmt: skip
    index = np.array([0, 1, 2])
    assert frame_weights(rounds, index, 4, 1.0, 1.0, 1.0, (0, 1)) is None
    # in view and turning: weighted; forward in view, turning out of view or while searching: not
    weights = frame_weights(rounds, index, 4, 5.0, 0.5, 3.0, (0, 1))
    assert weights is not None and weights.tolist() == [[3, 1, 5, 1], [0.5, 3, 1, 1], [5, 1, 1, 1]]
    # from 10 degrees off: the turns to a target 0.1 rad (5.7 degrees) off count once; from 5, three times
    wide = (2.0, 0.3, 0.0)  # 17 degrees off, in view
    rounds.goals[1][2] = wide
    rounds.labels[1][2] = 1
    weights = frame_weights(rounds, index, 4, 5.0, 0.5, 3.0, (0, 1), steer_from_deg=10.0)
    assert weights is not None and weights.tolist() == [[1, 1, 5, 1], [0.5, 1, 3, 1], [5, 1, 1, 1]]
    weights = frame_weights(rounds, index, 4, 1.0, 1.0, 3.0, (0, 1), steer_from_deg=5.0)
    assert weights is not None and weights.tolist() == [[3, 1, 1, 1], [1, 3, 3, 1], [1, 1, 1, 1]]

    encoder, _, _ = cue
    cue_dataset(tmp_path / "goals", 20, seed=3, goals=True)  # frame 0: the target in view, the label a turn or not
    common = {"data": [str(tmp_path / "goals")], "network": "paper_gru", "init": str(encoder), "epochs": 1,
              "batch_size": 8, "seed": 0, "quiet": True}  # fmt: skip
    runs = [train(TrainConfig(out=str(tmp_path / f"t{w}.st"), steer_weight=w, **common)) for w in (1.0, 5.0)]  # type: ignore[arg-type]
    assert runs[0]["history"][0]["train_loss"] != runs[1]["history"][0]["train_loss"]
    assert load_model(tmp_path / "t5.0.st")[1].training["config"]["steer_weight"] == 5.0
    with pytest.raises(ValueError, match="steer_weight is a weight > 0"):
        train(TrainConfig(out=str(tmp_path / "x.st"), steer_weight=0.0, **common))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="steer_from_deg is an angle"):  # it narrows a weight, none here
        train(TrainConfig(out=str(tmp_path / "x.st"), steer_from_deg=10.0, **common))  # type: ignore[arg-type]
    assert not (tmp_path / "x.st").exists()


def test_a_mirrored_training_learns_the_turns_its_data_shows_one_way_only(cue: tuple[Path, Path, Path],
                                                                         tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.train_recurrent import Rounds, frame_weights

    # a mirrored round's search frames count for nothing, its others as the weights say
    goals = [np.array([(np.nan,) * 3, (2.0, 0.1, 0.0)], np.float32)] * 2  # searching, then in view
    rounds = Rounds([np.zeros((2, 2), np.float16)] * 2, [np.array([0, 1])] * 2, [(0, 0), (0, 0)], goals=goals,
                    mirrored=[False, True])  # fmt: skip
    assert frame_weights(rounds, np.array([0]), 2, 1.0, 1.0) is None
    assert frame_weights(rounds, np.array([0, 1]), 2, 1.0, 1.0, 4.0, (0, 1)).tolist() == [[1, 4], [0, 4]]  # type: ignore[union-attr]
    # --search-weight counts the search frames as they are, never a mirror's
    assert frame_weights(rounds, np.array([0, 1]), 2, 1.0, 1.0, 1.0, (), 2.0).tolist() == [[2, 1], [0, 1]]  # type: ignore[union-attr]

    encoder, _, _ = cue
    cue_dataset(tmp_path / "left", 60, seed=5, goals=True, actions=(0, 2))  # cues ahead or on the left only
    cue_dataset(tmp_path / "right", 20, seed=6, actions=(3,))  # cues on the right: turn_right
    common = {"data": [str(tmp_path / "left")], "test": [str(tmp_path / "right")], "network": "paper_gru",
              "init": str(encoder), "epochs": 12, "batch_size": 8, "lr": 3e-3, "seed": 0, "quiet": True,
              "code_cache": str(tmp_path / "codes")}  # fmt: skip
    plain = train(TrainConfig(out=str(tmp_path / "plain.st"), **common))  # type: ignore[arg-type]
    mirrored = train(TrainConfig(out=str(tmp_path / "mirror.st"), mirror=True, **common))  # type: ignore[arg-type]
    assert plain["test_error"] > 0.9  # it never saw a right turn
    assert mirrored["test_error"] <= 0.1  # the mirror of a left cue is a right cue
    assert mirrored["rounds"] == 2 * plain["rounds"] and mirrored["mirrored_rounds"] == plain["rounds"]
    assert mirrored["val_samples"] == plain["val_samples"]  # validation is not mirrored
    shards = len(read_manifest(tmp_path / "left")["shards"]), len(read_manifest(tmp_path / "right")["shards"])
    assert len(list((tmp_path / "codes").glob("codes-*.npy"))) == 2 * shards[0] + shards[1]  # mirrors kept apart
    with pytest.raises(ValueError, match="search_weight is a weight > 0"):
        train(TrainConfig(**{**common, "out": str(tmp_path / "x.st"), "search_weight": 0.0}))
    with pytest.raises(DatasetError, match="mirror"):
        train(TrainConfig(**{**common, "data": [str(tmp_path / "right")], "out": str(tmp_path / "x.st"),
                             "mirror": True}))  # fmt: skip
    assert not (tmp_path / "x.st").exists()


def test_a_recurrent_training_reuses_the_codes_it_kept(cue: tuple[Path, Path, Path], tmp_path: Path) -> None:
    encoder, data, test = cue
    cache = tmp_path / "codes"

    def run(name: str, **kw: object) -> tuple[dict, dict]:
        out = tmp_path / f"{name}.safetensors"
        summary = train(TrainConfig(data=[str(data)], test=[str(test)], network="paper_gru", init=str(encoder),
                                    out=str(out), epochs=2, batch_size=8, seed=0, quiet=True, **kw))  # fmt: skip
        return summary, load_model(out)[0].state_dict()

    plain, plain_weights = run("plain")
    first, _ = run("first", code_cache=str(cache))
    shards = len(read_manifest(data)["shards"]) + len(read_manifest(test)["shards"])
    kept = sorted(cache.glob("codes-*.npy"))
    assert len(kept) == shards and {np.load(f).dtype for f in kept} == {np.dtype(np.float16)}
    stamps = {f: f.stat().st_mtime_ns for f in kept}
    second, second_weights = run("second", code_cache=str(cache))
    assert {f: f.stat().st_mtime_ns for f in kept} == stamps  # read, not made again
    for s in (first, second):
        assert (s["val_error"], s["test_error"]) == (plain["val_error"], plain["test_error"])
    for key, value in plain_weights.items():  # the same model as without a cache
        torch.testing.assert_close(second_weights[key], value, rtol=0, atol=0)
    # a damaged entry is made again
    np.save(kept[0], np.zeros((3, 500), np.float16))
    run("third", code_cache=str(cache))
    assert np.load(kept[0]).shape[0] > 3
    # the key follows the encoder's weights and the precision of its codes
    from prediction_server.train_recurrent import encoder_digest

    net, spec, _ = load_model(tmp_path / "second.safetensors")
    cpu = torch.device("cpu")
    digest = encoder_digest(net, spec, "bf16", cpu)
    assert digest == encoder_digest(net, spec, "bf16", cpu) != encoder_digest(net, spec, "fp32", cpu)
    with torch.no_grad():
        net.features[0].weight[0, 0, 0, 0] += 1e-3
    assert encoder_digest(net, spec, "bf16", cpu) != digest


def cycle_dataset(directory: Path, episodes: int, seed: int, source: str = "demo") -> None:
    """Frames of noise; a round starts with a random action and then goes round forward → turn_left →
    turn_right → forward: only the action before says the next one, no frame does."""
    rng = np.random.default_rng(seed)
    with DatasetWriter(directory, action_names=ACTIONS, frame_shape=(90, 120, 3), shard_size=64) as writer:
        for episode in range(episodes):
            action = int(rng.choice([0, 2, 3]))
            for step in range(12):
                frame = rng.integers(0, 60, (90, 120, 3), dtype=np.uint8)
                writer.add(frame, action, task="toy", source=source, seed=seed, episode=episode, step=step)
                action = {0: 2, 2: 3, 3: 0}[action]
            writer.maybe_flush()


def driven_dataset(directory: Path, episodes: int, seed: int) -> None:
    """Frames of noise, driven by a random policy (`taken`) and labelled by a teacher whose action follows the
    one performed before (forward → turn_left → turn_right → forward), not its own last label."""
    rng = np.random.default_rng(seed)
    after = {0: 2, 2: 3, 3: 0}
    with DatasetWriter(directory, action_names=ACTIONS, frame_shape=(90, 120, 3), shard_size=64, taken=True) as w:
        for episode in range(episodes):
            label = int(rng.choice([0, 2, 3]))
            for step in range(12):
                frame = rng.integers(0, 60, (90, 120, 3), dtype=np.uint8)
                performed = int(rng.choice([0, 2, 3]))
                w.add(frame, label, task="toy", source="dagger", seed=seed, episode=episode, step=step, taken=performed)
                label = after[performed]
            w.maybe_flush()


@pytest.fixture(scope="module")
def rgb_encoder(toy: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An `rgb_cnn` trained one epoch on the toy problem: an encoder for the rgb memories."""
    encoder = tmp_path_factory.mktemp("rgb") / "rgb.safetensors"
    train(TrainConfig(data=[str(toy[0])], network="rgb_cnn", out=str(encoder), epochs=1, batch_size=32, seed=0,
                      quiet=True))  # fmt: skip
    return encoder


def test_a_memory_that_reads_its_last_action_plays_on_from_its_own(rgb_encoder: Path, tmp_path: Path) -> None:
    from prediction_server.inference import Model

    encoder = rgb_encoder
    cycle_dataset(tmp_path / "train", 40, seed=3)
    cycle_dataset(tmp_path / "test", 12, seed=4)
    common = {"data": [str(tmp_path / "train")], "test": [str(tmp_path / "test")], "init": str(encoder),
              "epochs": 12, "batch_size": 8, "lr": 3e-3, "seed": 0, "quiet": True}  # fmt: skip
    out = tmp_path / "act.safetensors"
    summary = train(TrainConfig(network="rgb_gru_act", out=str(out), **common))  # type: ignore[arg-type]
    # fed the actions taken, it misses only a round's first frame (a guess: 2 in 3 wrong, 1 in 18 of the frames)
    assert summary["test_error"] <= 0.12 and summary["init"]["taken"] == "encoder"
    blind = train(TrainConfig(network="rgb_gru", out=str(tmp_path / "blind.safetensors"), **{**common, "epochs": 4}))  # type: ignore[arg-type]
    assert blind["test_error"] >= 0.4  # the same memory without the action: the frames say nothing
    # with half the previous actions hidden in training it still learns to use the ones it is shown
    hidden = {**common, "epochs": 8, "action_dropout": 0.5}
    dropped = train(TrainConfig(network="rgb_gru_act", out=str(tmp_path / "drop.st"), **hidden))  # type: ignore[arg-type]
    assert dropped["test_error"] <= 0.12
    hidden_weights = load_model(tmp_path / "drop.st")[0].state_dict()["gru.weight_ih_l0"]
    assert not torch.equal(hidden_weights, load_model(out)[0].state_dict()["gru.weight_ih_l0"])
    with pytest.raises(ValueError, match="reads its previous action"):
        train(TrainConfig(network="rgb_gru", out=str(tmp_path / "x.st"), action_dropout=0.5, **common))  # type: ignore[arg-type]
    # served a frame at a time, it carries its own argmax in its state and goes round from its first guess
    model = Model.from_file(out, "fp32")
    assert model.state_size == 128 + 3 and model.info()["state_feeds_argmax"] is True
    frames = load_frames(tmp_path / "test")[0][:12]
    served, state = served_round(model, frames)
    after = {"forward": "turn_left", "turn_left": "turn_right", "turn_right": "forward"}
    assert served[1:] == [after[a] for a in served[:-1]]
    assert state is not None and state[0, 128:].tolist() == [float(n == served[-1]) for n in model.spec.action_names]
    # playing (its argmax fed back) and training (those actions fed in) are the same computation
    net, spec, _ = load_model(out)
    with torch.no_grad():
        codes = net.encode(model.preprocess(frames))[None]
        played, _, end = net.member_outputs(codes)
        taken = played[0].argmax(-1)
        forced, _, forced_end = net.member_outputs(codes, actions=taken)
    assert [spec.action_names[i] for i in taken[0].tolist()] == served
    torch.testing.assert_close(forced[0], played[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(forced_end, end, rtol=1e-5, atol=1e-6)
    # labels that are not the actions taken are refused: rounds an agent drove, a collection with --noise
    cycle_dataset(tmp_path / "dagger", 2, seed=5, source="dagger")
    with pytest.raises(DatasetError, match="the teacher did not drive"):
        driven = {**common, "data": [str(tmp_path / "dagger")]}
        train(TrainConfig(network="rgb_gru_act", out=str(tmp_path / "x.st"), **driven))  # type: ignore[arg-type]
    noisy = read_manifest(tmp_path / "train")
    noisy["noise"] = {"probability": 0.1, "run": 1}
    (tmp_path / "train" / "manifest.json").write_text(json.dumps(noisy))
    with pytest.raises(DatasetError, match="collected with --noise"):
        train(TrainConfig(network="rgb_gru_act", out=str(tmp_path / "x.st"), **common))  # type: ignore[arg-type]
    assert not (tmp_path / "x.st").exists()


def test_a_memory_reads_the_actions_performed_where_the_data_records_them(rgb_encoder: Path, tmp_path: Path) -> None:
    """Rounds another policy drove (DAgger): the network is fed the actions performed, not the labels."""
    driven_dataset(tmp_path / "train", 40, seed=3)
    driven_dataset(tmp_path / "test", 12, seed=4)
    common = {"data": [str(tmp_path / "train")], "test": [str(tmp_path / "test")], "init": str(rgb_encoder),
              "epochs": 12, "batch_size": 8, "lr": 3e-3, "seed": 0, "quiet": True}  # fmt: skip
    summary = train(TrainConfig(network="rgb_gru_act", out=str(tmp_path / "act.st"), **common))  # type: ignore[arg-type]
    # the label follows the action performed before it: only a round's first frame is a guess (2 in 3 wrong)
    assert summary["test_error"] <= 0.12
    # fed its labels instead, the same network could not tell the next label (it follows an action it is not shown)
    from prediction_server.train_recurrent import encode_rounds, sequence_error

    net, spec, _ = load_model(tmp_path / "act.st")
    rounds = encode_rounds([str(tmp_path / "test")], net, spec, "fp32", torch.device("cpu"), taken=True)
    assert rounds.taken is not None and any((t != y).any() for t, y in zip(rounds.taken, rounds.labels, strict=True))
    error, _ = sequence_error(net, rounds)
    assert error == pytest.approx(summary["test_error"], abs=1e-5)  # recorded to 5 places
    rounds.taken = None
    assert sequence_error(net, rounds)[0] >= 0.4


def only_the_fc_layer_learnt(out: Path, encoder: Path) -> tuple[Any, Any]:
    """The network and spec at `out`, once the network is checked to hold `encoder`'s convolutions bit for bit
    and an fc layer that learnt from where `encoder`'s was (`tune_fc`)."""
    net, spec, _ = load_model(out)
    source = load_model(encoder)[0].state_dict()
    for key, value in net.state_dict().items():
        if key.startswith("features."):
            torch.testing.assert_close(value, source[key], rtol=0, atol=0)
    assert not torch.equal(net.state_dict()["head.1.weight"], source["head.1.weight"])
    return net, spec


def test_a_memory_can_train_its_encoders_fc_layer_too(cue: tuple[Path, Path, Path], rgb_encoder: Path,
                                                      tmp_path: Path) -> None:  # fmt: skip
    from prediction_server.inference import Model

    _, data, test = cue
    out, cache = tmp_path / "fc.safetensors", tmp_path / "codes"
    common = {"data": [str(data)], "test": [str(test)], "init": str(rgb_encoder), "epochs": 12, "batch_size": 8,
              "lr": 3e-3, "seed": 0, "code_cache": str(cache), "quiet": True}  # fmt: skip
    summary = train(TrainConfig(network="rgb_gru_fc", out=str(out), **common))  # type: ignore[arg-type]
    assert summary["test_error"] <= 0.05 and summary["init"] == {**summary["init"], "frozen": "convolutions"}
    net, spec = only_the_fc_layer_learnt(out, rgb_encoder)
    assert net.code_size == 70 * 8 * 11 and net.state_size == 128
    # its codes (the convolutions' output) are kept apart from rgb_gru's of the same encoder in one cache
    train(TrainConfig(network="rgb_gru", out=str(tmp_path / "plain.st"), **{**common, "epochs": 1}))  # type: ignore[arg-type]
    shapes = sorted({np.load(f).shape[1] for f in cache.iterdir()})
    shards = len(read_manifest(data)["shards"]) + len(read_manifest(test)["shards"])
    assert shapes == [500, 70 * 8 * 11] and len(list(cache.iterdir())) == 2 * shards
    # served a frame at a time (its convolutions under the serving precision, fc and memory in fp32) it answers
    # as the network plays a whole round
    for precision in ("fp32", "bf16"):
        model = Model.from_file(out, precision)
        frames = load_frames(test)[0][:12]
        served, state = served_round(model, frames)
        with torch.no_grad():
            played, _, end = net.member_outputs(net.encode(model.preprocess(frames))[None])
        if precision == "fp32":
            assert served == [spec.action_names[i] for i in played[0][0].argmax(-1).tolist()]
            torch.testing.assert_close(torch.as_tensor(state), end, rtol=1e-4, atol=1e-5)
        else:  # bf16 convolutions: a close answer, the same actions on these clear frames
            assert sum(a != b for a, b in zip(served, [spec.action_names[i] for i in played[0][0].argmax(-1)],
                                              strict=True)) <= 1  # fmt: skip


def test_a_tracker_learns_where_the_target_is_and_the_policy_reads_it_without_training_it(
    cue: tuple[Path, Path, Path], rgb_encoder: Path, tmp_path: Path
) -> None:
    from prediction_server.train_recurrent import member_losses

    _, _, test = cue
    encoder = rgb_encoder
    cue_dataset(tmp_path / "goals", 60, seed=3, goals=True)
    out = tmp_path / "track.safetensors"
    summary = train(TrainConfig(data=[str(tmp_path / "goals")], test=[str(test)], network="rgb_gru_track",
                                out=str(out), init=str(encoder), epochs=8, batch_size=8, lr=3e-3, seed=0,
                                aux_goal=1.0, quiet=True))  # fmt: skip
    assert summary["test_error"] <= 0.05 and summary["aux_goal"]["saved"] is True
    assert summary["history"][-1]["val_bearing_deg"] < 12  # "ahead" every time is 34 deg off
    net, _, _ = load_model(out)
    assert "track_out.weight" in net.state_dict() and net.state_size == 2 * 128 + 3
    # the policy's loss does not reach the tracker; the auxiliary loss does
    x, y = torch.randn(1, 6, 500), torch.tensor([[0, 2, 2, 0, 1, 1]])
    g = torch.tensor(np.tile([[0.5, 0.8, 1.0]], (1, 6, 1)), dtype=torch.float32)
    for weight in (0.0, 1.0):
        net.zero_grad()
        losses, _ = member_losses(net, x, y, g, torch.nn.ModuleList([net.track_out]), weight)
        sum(losses).backward()
        grad = net.track.weight_ih_l0.grad
        assert (grad is not None and bool(grad.abs().sum() > 0)) == bool(weight)
        assert net.gru.weight_ih_l0.grad is not None
    assert_served_as_played(out, load_frames(test)[0][:12])
    with pytest.raises(ValueError, match="tracker learns only from aux_goal"):
        train(TrainConfig(data=[str(tmp_path / "goals")], network="rgb_gru_track", init=str(encoder),
                          out=str(tmp_path / "x.st"), epochs=1, quiet=True))  # fmt: skip


def test_a_tracker_network_can_train_its_encoders_fc_layer_with_the_memory(
    cue: tuple[Path, Path, Path], rgb_encoder: Path, tmp_path: Path
) -> None:
    _, _, test = cue
    cue_dataset(tmp_path / "goals", 60, seed=3, goals=True)
    out = tmp_path / "track-fc.safetensors"
    summary = train(TrainConfig(data=[str(tmp_path / "goals")], test=[str(test)], network="rgb_gru_track_fc",
                                out=str(out), init=str(rgb_encoder), epochs=12, batch_size=8, lr=3e-3, seed=0,
                                aux_goal=1.0, quiet=True))  # fmt: skip
    assert summary["test_error"] <= 0.05 and summary["init"]["frozen"] == "convolutions"
    assert summary["history"][-1]["val_bearing_deg"] < 12  # "ahead" every time is 34 deg off
    net, _ = only_the_fc_layer_learnt(out, rgb_encoder)
    assert net.code_size == 70 * 8 * 11 and net.state_size == 2 * 128 + 3 and "track_out.weight" in net.state_dict()
    assert_served_as_played(out, load_frames(test)[0][:12])


def test_a_tracker_can_also_learn_whether_the_teacher_heads_for_a_target(
    cue: tuple[Path, Path, Path], rgb_encoder: Path, tmp_path: Path
) -> None:
    from prediction_server.networks import RecurrentNet, build_network
    from prediction_server.train_recurrent import aux_loss, goal_targets

    # the fourth target: 1 where the teacher heads for a target, 0 where it searches (NaN stays padding's)
    rows = goal_targets(np.array([[3.0, 0.5, 0.0], NO_GOAL, [9.0, -1.0, 4.0]], np.float32))
    assert rows.shape == (3, 4) and rows[:, 3].tolist() == [1.0, 0.0, 1.0] and np.isnan(rows[1, :3]).all()
    np.testing.assert_allclose(rows[2, :3], [np.sin(-1.0), np.cos(-1.0), 2.0], rtol=1e-6)
    # its loss: the squared error where there is a target, plus the cross-entropy of the logit on every frame
    net = build_network("rgb_gru_track_known")
    assert net.track_out.out_features == 4 and net.state_size == 2 * 128 + 3
    memory = torch.randn(1, 3, 128)
    g = torch.tensor(np.concatenate([rows, np.full((1, 4), np.nan, np.float32)])[None, :3])
    (loss,) = aux_loss(torch.nn.ModuleList([net.track_out]), [memory], g)
    said = net.track_out(memory[0])
    wanted = torch.nn.functional.mse_loss(said[[0, 2], :3], g[0, [0, 2], :3])
    wanted = wanted + torch.nn.functional.binary_cross_entropy_with_logits(said[:, 3], g[0, :, 3])
    torch.testing.assert_close(loss, wanted)
    # trained on rounds where the teacher searches whenever the cue said "ahead", the tracker tells them apart
    _, _, test = cue
    cue_dataset(tmp_path / "goals", 60, seed=3, goals=True, searching=0)
    out = tmp_path / "known.safetensors"
    summary = train(TrainConfig(data=[str(tmp_path / "goals")], test=[str(test)], network="rgb_gru_track_known",
                                out=str(out), init=str(rgb_encoder), epochs=8, batch_size=8, lr=3e-3, seed=0,
                                aux_goal=1.0, quiet=True))  # fmt: skip
    last = summary["history"][-1]
    assert summary["test_error"] <= 0.05 and "whether there is a target" in summary["aux_goal"]["targets"]
    assert last["val_known_error"] < 0.1  # about a third of the rounds search: guessing one answer is ~33 % off
    assert_served_as_played(out, load_frames(test)[0][:12])
    with pytest.raises(KeyError, match="no tracker part 'nope'"):
        RecurrentNet(3, tracker="nope")
