"""TLS and access tokens on both servers: configured once in the environment, a whole evaluation runs over
them; a wrong CA, a plaintext client, a TLS client of a plaintext server and a missing or wrong token each
get one clear error, and the server goes on serving."""

from __future__ import annotations

import ssl
from pathlib import Path

import pytest

from agent_client.evaluate import evaluate
from agent_client.launcher import Stack, start_simulator, stop_process
from protocol import Client, ErrorCode, ProtocolError
from protocol.security import ACCESS_TOKEN_ENV, TLS_CA_ENV, TLS_CERT_ENV, TLS_KEY_ENV, server_context
from protocol.thread import ServerThread
from tests.conftest import Certificates, ToyServer

ROOT = Path(__file__).resolve().parents[1]


def test_an_evaluation_runs_over_tls_with_tokens_configured_once(certificates: Certificates,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    for name, value in ((TLS_CERT_ENV, certificates.cert), (TLS_KEY_ENV, certificates.key),
                        (TLS_CA_ENV, certificates.ca), (ACCESS_TOKEN_ENV, "s3cret")):  # fmt: skip
        monkeypatch.setenv(name, value)  # both servers the launcher starts, and every client, read them
    with Stack(str(ROOT / "models" / "follow_line.safetensors")) as stack:
        summary = evaluate([stack.simulator], stack.predictor, task="follow_line", rounds=2, seed=1_000_000,
                           agents=2, progress=False)  # fmt: skip
        assert summary["rounds"] == 2 and summary["success_rate"] == 1.0
        host, port = stack.simulator.rsplit(":", 1)
        with pytest.raises(ConnectionError, match=r"speaks TLS: connect with --tls-ca"):
            Client(host, int(port), tls=False)
        other = ssl.create_default_context(cafile=certificates.other_ca)
        with pytest.raises(ConnectionError, match="certificate did not verify"):
            Client(host, int(port), tls=other)
        for token in (None, "guess"):
            monkeypatch.delenv(ACCESS_TOKEN_ENV, raising=False)
            if token:
                monkeypatch.setenv(ACCESS_TOKEN_ENV, token)
            for address in (stack.simulator, stack.predictor):
                with pytest.raises(ProtocolError) as refused:
                    Client.connect(address)
                assert refused.value.code == ErrorCode.NOT_ALLOWED and "access token" in refused.value.message
        monkeypatch.setenv(ACCESS_TOKEN_ENV, "s3cret")
        with Client.connect(stack.predictor) as client:  # still serving, to those who hold the token
            assert client.request("model_info")["network"] == "paper_cnn"


def test_a_tls_client_of_a_plaintext_server_is_told_so(certificates: Certificates) -> None:
    simulator = start_simulator()
    try:
        host, port = simulator.address.rsplit(":", 1)
        with pytest.raises(ConnectionError, match=r"TLS with .* failed: .*does it speak TLS"):
            Client(host, int(port), tls=ssl.create_default_context(cafile=certificates.ca))
        with Client(host, int(port), tls=False) as client:
            assert "follow_line" in [t["name"] for t in client.request("list_tasks")["tasks"]]
    finally:
        stop_process(simulator.process)


def test_beyond_loopback_without_tls_or_a_token_a_server_warns(certificates: Certificates,
                                                               capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    for kwargs, warned in (({}, True), ({"access_token": "t"}, False),
                           ({"tls": server_context(certificates.cert, certificates.key)}, False)):  # fmt: skip
        thread = ServerThread(ToyServer(**kwargs), host="0.0.0.0")
        thread.start()
        thread.stop()
        assert ("neither TLS" in capsys.readouterr().err) == warned
    with pytest.raises(ValueError, match="both --tls-cert and --tls-key"):
        server_context(certificates.cert, None)
