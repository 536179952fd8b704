"""The Node.js client in `examples/`, written from PROTOCOL.md alone, plays the same rounds as the Python
agent: same seeds and model, same outcomes (the policy is a deterministic argmax), with a feed-forward model and
with a recurrent one whose state the client carries from frame to frame. Skipped without `node`."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from agent_client.demo import shipped_model
from agent_client.launcher import Stack
from agent_client.links import PredictorLink, SimLink
from agent_client.lockstep import play_policy_round
from prediction_server.modelfile import ModelSpec, save_model
from protocol.security import ACCESS_TOKEN_ENV, TLS_CA_ENV, TLS_CERT_ENV, TLS_KEY_ENV
from tests.conftest import Certificates

NODE = shutil.which("node")
CLIENT = Path(__file__).resolve().parent.parent / "examples" / "node_client.js"


@pytest.mark.skipif(NODE is None, reason="node is not installed")
@pytest.mark.parametrize("task", ["reach_flag", "reach_correct_object"])
def test_the_node_client_plays_the_rounds_the_python_agent_plays(task: str) -> None:
    seeds = [1_000_000, 1_000_001]
    with Stack(shipped_model(task)) as stack:
        command = [NODE, str(CLIENT), stack.simulator, stack.predictor, "--task", task, "--seed", str(seeds[0])]
        done = subprocess.run([*command, "--rounds", "2"], capture_output=True, text=True, timeout=50)
        assert done.returncode == 0, done.stderr
        rounds = json.loads(done.stdout.strip().splitlines()[-1])["rounds"]
        sim, predictor = SimLink(stack.simulator), PredictorLink(stack.predictor)
        try:
            expected = [play_policy_round(sim, predictor, task, s, sim.time_limit(task)) for s in seeds]
        finally:
            sim.close()
            predictor.close()
    assert [r["seed"] for r in rounds] == seeds
    assert [(r["success"], r["frames"], r["collisions"]) for r in rounds] == [
        (e["success"], e["frames"], e["collisions"]) for e in expected
    ]


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_the_node_client_plays_over_tls_with_an_access_token(certificates: Certificates,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    for name, value in ((TLS_CERT_ENV, certificates.cert), (TLS_KEY_ENV, certificates.key),
                        (TLS_CA_ENV, certificates.ca), (ACCESS_TOKEN_ENV, "s3cret")):  # fmt: skip
        monkeypatch.setenv(name, value)
    with Stack(shipped_model("follow_line")) as stack:
        command = [NODE, str(CLIENT), stack.simulator, stack.predictor, "--task", "follow_line", "--rounds", "1"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=50)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout.strip().splitlines()[-1])["rounds"][0]["success"]
        monkeypatch.setenv(ACCESS_TOKEN_ENV, "guess")
        refused = subprocess.run(command, capture_output=True, text=True, timeout=50)
        assert refused.returncode == 1 and "not_allowed" in refused.stderr


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_the_node_client_asks_for_uncertainty_scores(tmp_path: Path) -> None:
    torch.manual_seed(0)
    spec = ModelSpec("paper_cnn", {"heads": 2, "dropout": 0.3})
    save_model(tmp_path / "committee.safetensors", spec.build(), spec)
    with Stack(str(tmp_path / "committee.safetensors")) as stack:
        command = [NODE, str(CLIENT), stack.simulator, stack.predictor, "--task", "follow_line", "--rounds", "1",
                   "--scores", "disagreement,bald"]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=50)
    assert done.returncode == 0, done.stderr
    means = json.loads(done.stdout.strip().splitlines()[-1])["rounds"][0]["mean_scores"]
    assert set(means) == {"disagreement", "bald"} and all(v > 0 for v in means.values())
    with Stack(shipped_model("follow_line")) as stack:  # one head: the server says why, in one line
        done = subprocess.run([NODE, str(CLIENT), stack.simulator, stack.predictor, "--task", "follow_line",
                               "--rounds", "1", "--scores", "disagreement"], capture_output=True, text=True,
                              timeout=50)  # fmt: skip
    assert done.returncode == 1 and "has one" in done.stderr


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_the_node_client_reports_a_protocol_error_in_one_line() -> None:
    with Stack(None) as stack:
        # the simulator in the predictor's place: the client checks the kind each hello names
        done = subprocess.run([NODE, str(CLIENT), stack.simulator, stack.simulator, "--rounds", "1"],
                              capture_output=True, text=True, timeout=30)  # fmt: skip
    assert done.returncode == 1 and "expected a simulator and a predictor" in done.stderr
