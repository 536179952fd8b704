"""The server base over real sockets: handshake, errors as data, bad input, many clients, shutdown."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from protocol import PROTOCOL_VERSION, AsyncClient, Client, ErrorCode, ProtocolError, encode_image, pack
from protocol.framing import HEADER, ConnectionClosed, recv_message, send_message
from protocol.security import client_context
from protocol.thread import ServerThread
from tests.conftest import ToyServer


def raw(address: tuple[str, int], greet: bool = True) -> socket.socket:
    """A socket to the server, in TLS where the test's clients speak it (`toy_server`'s tls run)."""
    sock = socket.create_connection(address, timeout=5)
    context = client_context()
    if context is not None:
        sock = context.wrap_socket(sock, server_hostname=address[0])
    if greet:
        send_message(sock, {"id": 0, "op": "hello", "protocol": PROTOCOL_VERSION, "client": "raw"})
        assert recv_message(sock)["ok"]
    return sock


def still_serving(address: tuple[str, int]) -> None:
    with Client(*address, name="witness") as client:
        assert client.request("add", a=2, b=3)["sum"] == 5


def test_hello_reply_describes_the_server(toy_server: tuple[str, int]) -> None:
    with Client(*toy_server, name="t") as client:
        info = client.server_info
    assert info["server"] == "toy" and info["protocol"] == PROTOCOL_VERSION
    assert {"hello", "echo", "add"} <= set(info["ops"])
    assert info["limits"]["max_message"] > 64 * 90 * 120 * 3


def test_image_round_trip_over_tcp(toy_server: tuple[str, int]) -> None:
    frame = np.random.default_rng(1).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    with Client(*toy_server) as client:
        reply = client.request("echo", image=encode_image(frame))
    assert reply["sum"] == int(frame.sum())
    assert reply["image"]["data"] == frame.tobytes()


def test_pipelined_requests_get_their_own_replies(toy_server: tuple[str, int]) -> None:
    with Client(*toy_server) as client:
        ids = [client.send("add", a=i, b=1000) for i in range(50)]
        for i, request_id in reversed(list(enumerate(ids))):
            assert client.receive(request_id)["sum"] == i + 1000


def test_wrong_protocol_version_is_refused(toy_server: tuple[str, int]) -> None:
    sock = raw(toy_server, greet=False)
    send_message(sock, {"id": 1, "op": "hello", "protocol": PROTOCOL_VERSION + 1, "client": "future"})
    reply = recv_message(sock)
    assert reply["error"]["code"] == ErrorCode.PROTOCOL_VERSION
    assert "speaks protocol 1" in reply["error"]["message"]


def test_op_before_hello_is_not_ready(toy_server: tuple[str, int]) -> None:
    sock = raw(toy_server, greet=False)
    send_message(sock, {"id": 1, "op": "add", "a": 1, "b": 2})
    reply = recv_message(sock)
    assert reply["id"] == 1 and reply["error"]["code"] == ErrorCode.NOT_READY


@pytest.mark.parametrize(
    ("message", "code"),
    [
        ({"id": 3, "op": "no_such_op"}, ErrorCode.UNKNOWN_OP),
        ({"op": "add"}, ErrorCode.BAD_MESSAGE),
        ({"id": 4}, ErrorCode.BAD_MESSAGE),
        ({"id": True, "op": "add"}, ErrorCode.BAD_MESSAGE),
        ({"id": 5, "op": "add", "a": "1", "b": 2}, ErrorCode.BAD_ARGUMENT),
        ({"id": 6, "op": "echo", "image": {"shape": [90, 120, 3], "dtype": "uint8", "data": b"x"}}, "bad_argument"),
        ({"id": 7, "op": "boom"}, ErrorCode.INTERNAL),
    ],
)
def test_bad_requests_get_typed_errors_and_the_connection_goes_on(
    toy_server: tuple[str, int], message: dict, code: str
) -> None:
    sock = raw(toy_server)
    send_message(sock, message)
    reply = recv_message(sock)
    assert reply["ok"] is False and reply["error"]["code"] == code, reply
    assert reply["error"]["message"]
    send_message(sock, {"id": 99, "op": "add", "a": 1, "b": 1})
    assert recv_message(sock) == {"id": 99, "ok": True, "sum": 2}


@pytest.mark.parametrize(
    "body", [b"\xc1\xc1\xc1", msgpack.packb([1, 2]), msgpack.packb("a string"), msgpack.packb({1: "int key"})]
)
def test_bodies_that_are_not_messages_are_answered_and_the_stream_goes_on(
    toy_server: tuple[str, int], body: bytes
) -> None:
    sock = raw(toy_server)
    sock.sendall(HEADER.pack(len(body)) + body)
    reply = recv_message(sock)
    assert reply["id"] is None and reply["error"]["code"] == ErrorCode.BAD_MESSAGE
    send_message(sock, {"id": 2, "op": "add", "a": 1, "b": 1})
    assert recv_message(sock)["sum"] == 2


def test_huge_length_prefix_is_refused_without_allocating_and_closed(toy_server: tuple[str, int]) -> None:
    sock = raw(toy_server)
    sock.sendall(HEADER.pack(0xFFFFFFFF) + b"abc")
    reply = recv_message(sock)
    assert reply["error"]["code"] == ErrorCode.MESSAGE_TOO_LARGE
    with pytest.raises((ConnectionClosed, ConnectionResetError)):
        recv_message(sock)
    still_serving(toy_server)


def test_truncated_body_then_close_and_random_bytes_leave_the_server_serving(toy_server: tuple[str, int]) -> None:
    sock = raw(toy_server)
    body = pack({"id": 1, "op": "add", "a": 1, "b": 2})
    sock.sendall(HEADER.pack(len(body)) + body[:5])
    sock.close()
    rng = np.random.default_rng(7)
    for _ in range(20):
        junk = raw(toy_server, greet=False)
        junk.sendall(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        junk.close()
    still_serving(toy_server)


def test_a_handler_that_raises_hurts_only_its_own_request(toy_server: tuple[str, int]) -> None:
    with Client(*toy_server) as a, Client(*toy_server) as b:
        with pytest.raises(ProtocolError) as info:
            a.request("boom")
        assert info.value.code == ErrorCode.INTERNAL and "fell over" in info.value.message
        assert b.request("add", a=1, b=2)["sum"] == 3
        assert a.request("add", a=2, b=2)["sum"] == 4


def test_two_hundred_clients_at_once_each_get_their_own_replies(toy_server: tuple[str, int]) -> None:
    clients = [Client(*toy_server, name=f"c{i}") for i in range(200)]
    try:
        ids = [(client, i, client.send("add", a=i, b=i * 1000)) for i, client in enumerate(clients)]
        for client, i, request_id in reversed(ids):
            assert client.receive(request_id)["sum"] == i * 1001
    finally:
        for client in clients:
            client.close()


def test_async_client_pipelines_many_requests(toy_server: tuple[str, int]) -> None:
    async def main() -> list[int]:
        client = await AsyncClient.connect(*toy_server, name="async")
        try:
            naps = [client.request("nap", seconds=0.01) for _ in range(3)]
            adds = [client.request("add", a=i, b=1) for i in range(100)]
            results = await asyncio.gather(*adds, *naps)
        finally:
            await client.close()
        return [r["sum"] for r in results[:100]]

    assert asyncio.run(main()) == [i + 1 for i in range(100)]


def test_connect_errors_are_clear() -> None:
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    listener.close()
    with pytest.raises(ConnectionError, match=f"cannot connect to 127.0.0.1:{port}"):
        Client("127.0.0.1", port)


def test_a_peer_that_is_not_ours_is_named_as_such() -> None:
    listener = socket.create_server(("127.0.0.1", 0))

    def speak_http() -> None:
        conn, _ = listener.accept()
        conn.recv(100)
        conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n")
        conn.close()

    threading.Thread(target=speak_http, daemon=True).start()
    with pytest.raises(ConnectionError, match="does not speak this protocol"):
        Client(*listener.getsockname()[:2])
    listener.close()


def test_idle_connections_are_closed() -> None:
    with ServerThread(ToyServer(idle_timeout=0.2)) as address:
        sock = raw(address)
        time.sleep(0.6)
        with pytest.raises((ConnectionClosed, ConnectionResetError)):
            recv_message(sock)


def test_shutdown_finishes_in_flight_requests() -> None:
    server = ToyServer()
    thread = ServerThread(server)
    address = thread.start()
    with Client(*address) as client:
        request_id = client.send("nap", seconds=0.3)
        assert server.napping.wait(10)  # the request is in flight
        thread.stop(grace=5)
        assert client.receive(request_id)["slept"] is True


def test_serve_process_announces_its_port_and_stops_on_sigterm() -> None:
    code = "from tests.conftest import ToyServer; ToyServer(announce_naps=True).run('127.0.0.1', 0)"
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=os.path.dirname(os.path.dirname(__file__))
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        assert line.startswith("listening on 127.0.0.1:")
        port = int(line.rsplit(":", 1)[1])
        with Client("127.0.0.1", port) as client:
            request_id = client.send("nap", seconds=0.3)
            assert proc.stdout.readline().strip() == "napping"  # the request is in flight
            proc.send_signal(signal.SIGTERM)
            assert client.receive(request_id)["slept"] is True
        assert proc.wait(timeout=10) == 0
    finally:
        proc.kill()
