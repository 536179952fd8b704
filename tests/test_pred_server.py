"""The prediction server over real TCP: equality with in-process, no mix-ups, hot swap, bad input."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from prediction_server.inference import Model
from prediction_server.modelfile import ModelSpec, save_model
from prediction_server.server import PredictionServer
from protocol import Client, ErrorCode, ProtocolError, encode_image
from protocol.thread import ServerThread


def make_model(directory: Path, name: str, network: str = "small_cnn", seed: int = 0) -> Path:
    torch.manual_seed(seed)
    spec = ModelSpec(network)
    path = directory / f"{name}.safetensors"
    save_model(path, spec.build(), spec)
    return path


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[tuple[str, int], Path]]:
    path = make_model(tmp_path, "first")
    server = PredictionServer(Model.from_file(path, "fp32"), models_dir=tmp_path, max_batch=16, max_wait_ms=2,
                              model_control=True)  # fmt: skip
    thread = ServerThread(server)
    yield thread.start(), tmp_path
    thread.stop()


def frames(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 90, 120, 3), dtype=np.uint8)


def test_served_predictions_equal_in_process(served: tuple) -> None:
    address, directory = served
    local = Model.from_file(directory / "first.safetensors", "fp32")
    batch = frames(5, 1)
    expected = local.predict(batch)
    with Client(*address, expect="predictor") as client:
        for i in range(5):
            reply = client.request("predict", image=encode_image(batch[i]))
            np.testing.assert_allclose(list(reply["probs"].values()), expected.probs[i], rtol=1e-4, atol=1e-6)
            assert reply["action"] == expected.actions[i]
            assert reply["entropy"] == pytest.approx(expected.entropy[i], rel=1e-4)
            assert reply["model"] == {"name": "first", "version": local.version}
        reply = client.request("predict_batch", images=encode_image(batch))
        np.testing.assert_allclose([list(r["probs"].values()) for r in reply["results"]], expected.probs, atol=1e-5)
        info = client.request("model_info")
        assert info["network"] == "small_cnn" and info["action_names"] == ["turn_left", "turn_right", "forward"]


def test_thirty_two_clients_each_get_their_own_answers(served: tuple) -> None:
    address, directory = served
    local = Model.from_file(directory / "first.safetensors", "fp32")
    mine = {i: frames(4, 100 + i) for i in range(32)}
    expected = {i: local.predict(f).probs for i, f in mine.items()}
    failures: list[str] = []
    barrier = threading.Barrier(32)

    def agent(i: int) -> None:
        with Client(*address, name=f"agent{i}") as client:
            barrier.wait()
            for k in range(4):
                reply = client.request("predict", image=encode_image(mine[i][k]))
                if not np.allclose(list(reply["probs"].values()), expected[i][k], atol=1e-4):
                    failures.append(f"agent {i} frame {k}")

    threads = [threading.Thread(target=agent, args=(i,)) for i in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not failures
    with Client(*address) as client:
        stats = client.request("stats")
    assert stats["requests"] >= 128
    assert max(int(k) for k in stats["batch_sizes"]) > 1, "requests from many clients should share batches"


def test_hot_swap_under_load(served: tuple) -> None:
    address, directory = served
    make_model(directory, "second", network="paper_cnn", seed=5)  # a whole new architecture
    make_model(directory, "broken")
    (directory / "broken.safetensors").write_bytes(b"\x00" * 64)
    versions: list[list[str]] = [[] for _ in range(8)]
    errors: list[str] = []
    stop = threading.Event()

    def agent(i: int) -> None:
        with Client(*address, name=f"agent{i}") as client:
            while not stop.is_set():
                try:
                    versions[i].append(
                        client.request("predict", image=encode_image(frames(1, i)[0]))["model"]["version"]
                    )
                except Exception as exc:
                    errors.append(repr(exc))

    threads = [threading.Thread(target=agent, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    with Client(*address) as admin:
        while min(len(v) for v in versions) < 5:
            threading.Event().wait(0.01)
        with pytest.raises(ProtocolError) as failed:
            admin.request("load_model", path="broken.safetensors")
        assert failed.value.code == ErrorCode.MODEL_ERROR and "still serving first" in failed.value.message
        old = admin.request("model_info")["version"]
        swapped = admin.request("load_model", path="second.safetensors")
        new = swapped["model"]["version"]
        assert swapped["previous"]["version"] == old and new != old and swapped["model"]["network"] == "paper_cnn"
        counts = [len(v) for v in versions]
        while any(len(v) < c + 5 for v, c in zip(versions, counts, strict=True)):
            threading.Event().wait(0.01)
    stop.set()
    for t in threads:
        t.join(timeout=30)
    assert not errors
    for seen in versions:
        assert seen[0] == old and seen[-1] == new
        first_new = seen.index(new)
        assert all(v == old for v in seen[:first_new]) and all(v == new for v in seen[first_new:])


@pytest.mark.parametrize(
    ("op", "fields", "code", "match"),
    [
        ("predict", {"image": encode_image(np.zeros((90, 120, 4), np.uint8))}, "bad_argument", "expected"),
        ("predict", {"image": encode_image(np.zeros((90, 120, 3), np.float32))}, "bad_argument", "dtype"),
        ("predict", {}, "bad_argument", "image"),
        ("predict_batch", {"images": encode_image(np.zeros((17, 90, 120, 3), np.uint8))}, "bad_argument", "1 to 16"),
        ("load_model", {"path": "../../etc/passwd"}, "bad_argument", "outside the models directory"),
        ("load_model", {"path": "absent.safetensors"}, "model_error", "does not exist"),
        (
            "predict",
            {"image": encode_image(np.zeros((90, 120, 3), np.uint8)), "scores": ["bald"]},
            "bad_argument",
            "no dropout",
        ),
        (
            "predict",
            {"image": encode_image(np.zeros((90, 120, 3), np.uint8)), "scores": ["disagreement"]},
            "bad_argument",
            "has one",
        ),
        (
            "predict",
            {"image": encode_image(np.zeros((90, 120, 3), np.uint8)), "scores": ["vibes"]},
            "bad_argument",
            "no score 'vibes'",
        ),
        (
            "predict",
            {"image": encode_image(np.zeros((90, 120, 3), np.uint8)), "scores": "bald"},
            "bad_argument",
            "list of score names",
        ),
        (
            "predict",
            {"image": encode_image(np.zeros((90, 120, 3), np.uint8)), "scores": ["bald"], "passes": 1},
            "bad_argument",
            "passes must be",
        ),
    ],
)
def test_bad_input_is_typed_and_the_connection_goes_on(
    served: tuple, op: str, fields: dict, code: str, match: str
) -> None:
    address, _ = served
    with Client(*address) as client:
        with pytest.raises(ProtocolError, match=match) as info:
            client.request(op, **fields)
        assert info.value.code == code
        assert client.request("predict", image=encode_image(frames(1, 0)[0]))["model"]["name"] == "first"


def test_a_recurrent_models_state_travels_with_its_frames(tmp_path: Path) -> None:
    """Served over TCP, each row's state comes back and goes out with its next frame; the answers are those of
    the whole rounds run in process; a state another model made starts over; a bad state is refused."""
    from agent_client.links import PredictorLink

    path = make_model(tmp_path, "memory", network="paper_gru", seed=2)
    make_model(tmp_path, "other", network="paper_gru", seed=3)
    local = Model.from_file(path, "fp32")
    rounds = [frames(6, seed) for seed in (10, 11, 12)]  # three agents, six frames each
    with torch.inference_mode():  # the reference: every round's frames through the memory at once
        codes = torch.stack([local.module.encode(local.preprocess(r)) for r in rounds])
        expected = torch.softmax(local.module.sequence(codes)[0], dim=-1).numpy()
    server = PredictionServer(local, models_dir=tmp_path, max_batch=16, max_wait_ms=2, model_control=True)
    thread = ServerThread(server)
    address = thread.start()
    try:
        link = PredictorLink(f"{address[0]}:{address[1]}")
        memory: list = [None, None, None]
        for t in range(6):
            results = link.predict_batch(np.stack([r[t] for r in rounds]), memory=memory)
            memory = [r["memory"] for r in results]
            got = np.array([list(r["probs"].values()) for r in results])
            np.testing.assert_allclose(got, expected[:, t], rtol=1e-4, atol=1e-5)
        zero_state = link.predict(rounds[0][0])
        assert zero_state["memory"].version == local.version
        np.testing.assert_allclose(list(zero_state["probs"].values()), expected[0, 0], rtol=1e-4, atol=1e-5)
        with Client(*address) as client:
            state = encode_image(np.zeros((1, 7), np.float32))
            for fields, match in (({"state": state, "state_version": local.version}, "7 columns"),
                                  ({"state": encode_image(np.full((1, 128), np.nan, np.float32)),
                                    "state_version": local.version}, "NaN"),
                                  ({"state": encode_image(np.zeros((1, 128)))}, "state_version"),
                                  ({"state": encode_image(np.zeros((1, 128))), "state_version": local.version},
                                   "float32")):  # fmt: skip
                with pytest.raises(ProtocolError, match=match) as info:
                    client.request("predict", image=encode_image(rounds[0][0]), **fields)
                assert info.value.code == "bad_argument"
            client.request("load_model", path="other.safetensors")
            reply = client.request("predict_batch", images=encode_image(np.stack([r[0] for r in rounds])),
                                   state=encode_image(np.stack([m.state for m in memory])),
                                   state_version=local.version)  # fmt: skip
            assert reply["state_reset"] is True and reply["model"]["name"] == "other"
        link.close()
    finally:
        thread.stop()


def test_a_model_that_reads_its_last_action_is_told_the_one_performed(tmp_path: Path) -> None:
    """A tracker's state carries its own argmax as the action taken; sent with `taken` (the action performed
    where it was not the answer) over TCP it answers as its network does on the actions performed; a bad
    `taken` is refused."""
    from agent_client.links import PredictorLink
    from prediction_server.networks import mean_policy

    path = make_model(tmp_path, "tracker", network="rgb_gru_track", seed=4)
    local = Model.from_file(path, "fp32")
    names = list(local.spec.action_names)
    rounds = [frames(6, seed) for seed in (20, 21)]
    performed = np.random.default_rng(0).integers(0, len(names), (2, 6))  # what the agents did, not the argmax
    with torch.inference_mode():
        codes = torch.stack([local.module.encode(local.preprocess(r)) for r in rounds])
        logits, _, _ = local.module.member_outputs(codes, actions=torch.as_tensor(performed))
        expected = torch.softmax(mean_policy(logits), dim=-1).numpy()
    thread = ServerThread(PredictionServer(local, models_dir=tmp_path, max_batch=16, max_wait_ms=2))
    address = thread.start()
    try:
        link = PredictorLink(f"{address[0]}:{address[1]}")
        memory: list = [None, None]
        taken: list = [None, None]
        told = 0
        for t in range(6):
            results = link.predict_batch(np.stack([r[t] for r in rounds]), memory=memory, taken=taken)
            got = np.array([list(r["probs"].values()) for r in results])
            np.testing.assert_allclose(got, expected[:, t], rtol=1e-4, atol=1e-5)
            memory = [r["memory"] for r in results]
            taken = [names[a] if names[a] != r["action"] else None
                     for a, r in zip(performed[:, t], results, strict=True)]  # fmt: skip
            told += sum(a is not None for a in taken) if t < 5 else 0
        assert told > 0  # the check above saw states that were told another action than their answer
        memory_one, taken_one = None, None  # the first agent alone, a frame a request (`predict`)
        for t in range(6):
            result = link.predict(rounds[0][t], memory_one, taken_one)
            np.testing.assert_allclose(list(result["probs"].values()), expected[0, t], rtol=1e-4, atol=1e-5)
            memory_one = result["memory"]
            taken_one = names[performed[0, t]] if names[performed[0, t]] != result["action"] else None
        with Client(*address) as client:
            state = {"state": encode_image(np.stack([m.state for m in memory])), "state_version": local.version}
            two = encode_image(np.stack([r[0] for r in rounds]))
            for fields, match in (({**state, "taken": ["jump", None]}, "'jump'; model tracker acts by"),
                                  ({**state, "taken": [names[0]]}, "1 entries for 2 state rows"),
                                  ({**state, "taken": "forward"}, "a list of action names"),
                                  ({"taken": [names[0], None]}, "send it with the state")):  # fmt: skip
                with pytest.raises(ProtocolError, match=match) as info:
                    client.request("predict_batch", images=two, **fields)
                assert info.value.code == "bad_argument"
            assert client.request("predict_batch", images=two, **state)["results"]  # the connection goes on
        link.close()
    finally:
        thread.stop()
