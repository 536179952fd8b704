"""Uncertainty scores on the prediction server: a frame network with heads and dropout, served over real TCP,
gives each frame's `disagreement` and `bald` as computed in process, batched with requests that ask for none,
each frame's score independent of its batch; training keeps the members apart."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from prediction_server.inference import Model, mutual_information
from prediction_server.modelfile import ModelSpec, load_model, save_model
from prediction_server.server import PredictionServer
from prediction_server.train import bootstrap, member_loss
from protocol import Client, encode_image
from protocol.thread import ServerThread


def frames(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, 90, 120, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[tuple[str, int], Path]]:
    directory = tmp_path_factory.mktemp("scores")
    torch.manual_seed(0)
    spec = ModelSpec("small_cnn", {"heads": 4, "dropout": 0.3})
    path = directory / "committee.safetensors"
    save_model(path, spec.build(), spec)
    server = PredictionServer(Model.from_file(path, "fp32"), models_dir=directory, max_batch=16, max_wait_ms=5)
    thread = ServerThread(server)
    yield thread.start(), path
    thread.stop()


def test_the_hyperparameters_travel_in_the_model_file(served: tuple) -> None:
    module, spec, _ = load_model(served[1])
    assert spec.hyperparameters == {"heads": 4, "dropout": 0.3}
    assert module.heads == 4 and module.dropout == pytest.approx(0.3)


def test_served_scores_are_those_computed_in_process_and_do_not_depend_on_the_batch(served: tuple) -> None:
    address, path = served
    local = Model.from_file(path, "fp32")
    batch = frames(6, 1)
    kept = local.predict(batch, keep_hidden=True)
    expected = local.scores(batch, kept.hidden, ["disagreement", "bald"], 8)
    assert (expected["disagreement"] > 0).all() and (expected["bald"] > 0).all()
    with Client(*address, expect="predictor") as client:
        reply = client.request("predict_batch", images=encode_image(batch), scores=["disagreement", "bald"], passes=8)
        got = reply["results"]
        np.testing.assert_allclose([r["scores"]["disagreement"] for r in got], expected["disagreement"], rtol=1e-4)
        np.testing.assert_allclose([r["scores"]["bald"] for r in got], expected["bald"], rtol=1e-4)
        np.testing.assert_allclose([list(r["probs"].values()) for r in got], kept.probs, atol=1e-5)
        alone = client.request("predict", image=encode_image(batch[3]), scores=["bald"], passes=8)
        assert alone["scores"]["bald"] == pytest.approx(expected["bald"][3], rel=1e-4)  # its masks are its own
        assert "scores" not in client.request("predict", image=encode_image(batch[3]))  # not asked: not sent
        more = client.request("predict", image=encode_image(batch[3]), scores=["bald"], passes=64)
        assert more["scores"]["bald"] != pytest.approx(alone["scores"]["bald"], rel=1e-6)  # other masks


def test_clients_that_ask_and_clients_that_do_not_share_batches(served: tuple) -> None:
    """Eight threads, half asking for scores: each gets what it asked for, batched with the others."""
    address, path = served
    local = Model.from_file(path, "fp32")
    errors: list[BaseException] = []

    def client(k: int) -> None:
        try:
            batch = frames(3, 10 + k)
            kept = local.predict(batch, keep_hidden=True)
            want = local.scores(batch, kept.hidden, ["disagreement"], 16)["disagreement"]
            with Client(*address) as c:
                for _ in range(5):
                    asked = {"scores": ["disagreement"]} if k % 2 else {}
                    got = c.request("predict_batch", images=encode_image(batch), **asked)["results"]
                    if k % 2:
                        np.testing.assert_allclose([r["scores"]["disagreement"] for r in got], want, rtol=1e-4)
                    else:
                        assert all("scores" not in r for r in got)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors[0]


def test_mutual_information_is_zero_where_samples_agree_and_grows_with_disagreement() -> None:
    same = np.tile([[0.2, 0.3, 0.5]], (1, 4, 1))
    split = np.array([[[1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0]]], float) * 0.98 + 0.02 / 3
    assert mutual_information(same)[0] == pytest.approx(0.0, abs=1e-9)
    assert mutual_information(split)[0] > 0.5  # near ln 2: two camps, each sure


def test_each_member_learns_on_its_own_bootstrap_half() -> None:
    weights = bootstrap(torch.arange(10_000), 5, seed=0)
    assert weights.mean().item() == pytest.approx(0.5, abs=0.02)
    assert not torch.equal(weights[:, 0], weights[:, 1])  # members see different halves
    assert torch.equal(weights, bootstrap(torch.arange(10_000), 5, seed=0))  # every epoch the same half
    assert not torch.equal(weights, bootstrap(torch.arange(10_000), 5, seed=1))
    logits = torch.zeros(4, 2, 3, requires_grad=True)
    y = torch.tensor([0, 1, 2, 0])
    member_loss(logits, y, torch.arange(4), 0).backward()
    mask = bootstrap(torch.arange(4), 2, 0)
    assert torch.equal(logits.grad.abs().sum(-1) > 0, mask.bool())  # a member learns only from its half
