"""What one misbehaving client or one bad model file can do to a server: get a clear error, and nothing else.

Each attack runs against a real prediction server on 127.0.0.1; afterwards a bystander connection must still
be served by the model it was served before.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from safetensors.torch import save as save_tensors

from agent_client.launcher import start_simulator, stop_process
from agent_client.soak import rss_mb
from prediction_server.inference import Model
from prediction_server.modelfile import FORMAT, MAX_MODEL_BYTES, ModelFileError, ModelSpec, read_model_file, save_model
from prediction_server.server import PredictionServer
from protocol import PROTOCOL_VERSION, Client, ProtocolError, encode_image
from protocol.framing import recv_message, send_message
from protocol.thread import ServerThread
from simulator_server.server import SimulatorServer
from tests.conftest import ToyServer


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[tuple[str, int], Path]]:
    torch.manual_seed(0)
    spec = ModelSpec("small_cnn")
    save_model(tmp_path / "first.safetensors", spec.build(), spec)
    server = PredictionServer(Model.from_file(tmp_path / "first.safetensors", "fp32"), models_dir=tmp_path,
                              model_control=True)  # fmt: skip
    thread = ServerThread(server)
    yield thread.start(), tmp_path
    thread.stop()


def still_first(address: tuple[str, int]) -> None:
    with Client(*address, name="bystander") as client:
        frame = np.zeros((90, 120, 3), np.uint8)
        assert client.request("predict", image=encode_image(frame))["model"]["name"] == "first"


def write_raw_model(path: Path, tensors: dict[str, torch.Tensor], **meta: object) -> Path:
    spec = ModelSpec("small_cnn")
    base = {"format": FORMAT, "network": "small_cnn", "hyperparameters": {}, "input_shape": [90, 120],
            "preprocessing": spec.preprocessing, "action_names": list(spec.action_names), "training": {},
            "world": None}  # fmt: skip
    path.write_bytes(save_tensors(tensors, metadata={"activenav": json.dumps({**base, **meta})}))
    return path


def small_weights() -> dict[str, torch.Tensor]:
    torch.manual_seed(1)
    return {k: v.clone() for k, v in ModelSpec("small_cnn").build().state_dict().items()}


def bad_model_files(directory: Path) -> dict[str, str]:
    """name -> what the error says."""
    os.mkfifo(directory / "fifo.safetensors")
    with open(directory / "huge.safetensors", "wb") as fh:  # sparse: no disk used, and never read
        fh.truncate(MAX_MODEL_BYTES + 1)
    weights = small_weights()
    nan = dict(weights)
    nan[next(iter(nan))] = torch.full_like(nan[next(iter(nan))], float("nan"))
    write_raw_model(directory / "nan.safetensors", nan)
    write_raw_model(directory / "actions.safetensors", weights, action_names=["forward", "rm -rf", "turn_left"])
    write_raw_model(directory / "hidden.safetensors", weights, hyperparameters={"hidden": 50000})
    write_raw_model(directory / "shape.safetensors", weights, input_shape=[90, 10**9])
    (directory / "deep.safetensors").write_bytes(struct.pack("<Q", 30000) + b"[" * 30000)
    return {
        "fifo.safetensors": "not a regular file",
        "huge.safetensors": "allowed",
        "nan.safetensors": "NaN",
        "actions.safetensors": "action_names",
        "hidden.safetensors": "does not fit",
        "shape.safetensors": "input_shape",
        "deep.safetensors": "not an ActiveNav model file",
    }


@pytest.mark.timeout(60)
def test_bad_model_files_are_model_errors_and_the_old_model_serves_on(served: tuple) -> None:
    address, directory = served
    cases = bad_model_files(directory)
    with Client(*address, name="admin", timeout=20) as admin:
        for name, says in cases.items():
            with pytest.raises(ProtocolError, match=says) as info:
                admin.request("load_model", path=name)
            assert info.value.code == "model_error" and name in str(info.value)
            assert "still serving first" in str(info.value)
            still_first(address)
        with pytest.raises(ProtocolError) as info:
            admin.request("load_model", path="a\0b.safetensors")
        assert info.value.code == "bad_argument"
    still_first(address)


def test_reading_a_bad_model_file_allocates_nothing_big(tmp_path: Path) -> None:
    cases = bad_model_files(tmp_path)
    for name, says in cases.items():
        with pytest.raises(ModelFileError, match=says):
            read_model_file(tmp_path / name)


def raw(address: tuple[str, int]) -> socket.socket:
    sock = socket.create_connection(address, timeout=10)
    send_message(sock, {"id": 0, "op": "hello", "protocol": PROTOCOL_VERSION, "client": "raw"})
    assert recv_message(sock)["ok"]
    return sock


def test_codec_edge_cases_are_bad_arguments_and_the_connection_goes_on(served: tuple) -> None:
    address, _ = served
    sock = raw(address)
    huge = {"shape": [2**60, 90, 120, 3], "dtype": "uint8", "data": b"\0" * 10}
    send_message(sock, {"id": 1, "op": "predict_batch", "images": huge})
    reply = recv_message(sock)
    assert not reply["ok"] and reply["error"]["code"] == "bad_argument"
    # a message of 70,000 empty arrays: refused after 65,536, not expanded into 70,000 lists and served
    body = msgpack.packb({"id": 2, "op": "predict", "junk": [[] for _ in range(70_000)]})
    sock.sendall(struct.pack(">I", len(body)) + body)
    reply = recv_message(sock)
    assert not reply["ok"] and reply["error"]["code"] == "bad_message" and "65536" in reply["error"]["message"]
    sock.close()
    still_first(address)


def toy(**limits: float) -> tuple[ServerThread, tuple[str, int]]:
    thread = ServerThread(ToyServer(**limits))
    return thread, thread.start()


def closed_by_server(sock: socket.socket, within: float) -> bool:
    """True when the server closes `sock` within `within` seconds (what it sends first is read and dropped)."""
    sock.settimeout(within)
    try:
        while sock.recv(65536):
            pass
    except TimeoutError:
        return False
    except ConnectionResetError:
        pass
    return True


def test_one_connection_pipelining_heavy_ops_does_not_hold_a_bystander() -> None:
    thread, address = toy(idle_timeout=30.0)
    try:
        bystander = Client(*address, name="bystander")
        attacker = raw(address)  # says hello as "raw"
        burst = b"".join(frame_bytes({"id": i, "op": "spin", "ms": 2}) for i in range(1, 201))
        attacker.sendall(burst)  # 200 × 2 ms of work in one write
        assert bystander.request("add", a=1, b=2)["sum"] == 3
        for _ in range(200):
            assert recv_message(attacker)["ok"]
        handled = thread.server.handled
        # round robin: the bystander's request is handled within the attacker's first turns, not after all 200
        assert handled.index("bystander") < 100, handled.index("bystander")
        bystander.close()
        attacker.close()
    finally:
        thread.stop()


def frame_bytes(message: dict) -> bytes:
    body = msgpack.packb(message)
    return struct.pack(">I", len(body)) + body


def test_connections_beyond_the_maximum_are_refused_with_overloaded() -> None:
    thread, address = toy(max_connections=3)
    try:
        held = [Client(*address, name=f"c{i}") for i in range(3)]
        extra = socket.create_connection(address, timeout=5)
        reply = recv_message(extra)
        assert (
            not reply["ok"] and reply["error"]["code"] == "overloaded" and "3 connections" in reply["error"]["message"]
        )
        assert closed_by_server(extra, 5)
        held.pop().close()
        with Client(*address, name="later") as later:  # a freed slot is served again
            assert later.request("add", a=2, b=2)["sum"] == 4
        assert held[0].request("add", a=1, b=1)["sum"] == 2
        for client in held:
            client.close()
    finally:
        thread.stop()


def test_a_silent_connection_is_closed_at_the_hello_deadline_and_a_trickle_cannot_keep_one_open() -> None:
    thread, address = toy(hello_timeout=0.3, idle_timeout=0.6)
    try:
        silent = socket.create_connection(address, timeout=5)
        assert closed_by_server(silent, 5)  # never said hello
        trickler = raw(address)
        trickler.settimeout(0.1)
        trickler.sendall(struct.pack(">I", 100_000))  # a request of 100,000 bytes is coming...
        closed = False
        for _ in range(60):  # ... one byte every 0.1 s: bytes, but never a whole request
            try:
                trickler.send(b"\0")
                if trickler.recv(1) == b"":
                    closed = True
                    break
            except TimeoutError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                closed = True
                break
        assert closed, "trickled bytes kept the connection open past its idle timeout"
        assert thread.server.counters["hello_timeouts"] == 1 and thread.server.counters["idle_timeouts"] == 1
    finally:
        thread.stop()


def test_model_control_is_off_by_default_and_then_needs_its_token(tmp_path: Path) -> None:
    torch.manual_seed(0)
    spec = ModelSpec("small_cnn")
    for name in ("first", "second"):
        save_model(tmp_path / f"{name}.safetensors", spec.build(), spec)
    plain = ServerThread(PredictionServer(tmp_path / "first.safetensors", models_dir=tmp_path))
    guarded = ServerThread(PredictionServer(tmp_path / "first.safetensors", models_dir=tmp_path, model_control=True,
                                            control_token="s3cret"))  # fmt: skip
    try:
        with Client(*plain.start(), name="admin") as admin:
            assert admin.server_info["limits"]["model_control"] is False
            with pytest.raises(ProtocolError, match="--model-control") as info:
                admin.request("load_model", path="second.safetensors")
            assert info.value.code == "not_allowed"
        with Client(*guarded.start(), name="admin") as admin:
            limits = admin.server_info["limits"]
            assert limits["model_control"] is True and limits["control_token"] is True
            for token in ({}, {"token": "wrong"}, {"token": 7}):
                with pytest.raises(ProtocolError, match="control token") as info:
                    admin.request("load_model", path="second.safetensors", **token)
                assert info.value.code == "not_allowed"
            assert admin.request("load_model", path="second.safetensors", token="s3cret")["model"]["name"] == "second"
    finally:
        plain.stop()
        guarded.stop()


def test_beyond_loopback_without_a_token_control_is_refused_with_a_warning(tmp_path: Path) -> None:
    torch.manual_seed(0)
    spec = ModelSpec("small_cnn")
    save_model(tmp_path / "first.safetensors", spec.build(), spec)
    ip = next((a for a in _local_addresses() if not a.startswith("127.")), None)
    if ip is None:
        pytest.skip("this machine has no address beyond loopback")
    proc = subprocess.Popen([sys.executable, "-m", "prediction_server.cli", "serve", "--model",
                             str(tmp_path / "first.safetensors"), "--host", ip, "--port", "0", "--model-control"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "ACTIVENAV_CONTROL_TOKEN": ""})  # fmt: skip
    try:
        assert proc.stdout is not None and proc.stderr is not None
        host, port = proc.stdout.readline().split()[-1].rsplit(":", 1)
        assert "beyond loopback" in proc.stderr.readline()
        with Client(host, int(port), name="remote") as admin:
            assert admin.server_info["limits"]["model_control"] is False
            with pytest.raises(ProtocolError, match="without a --control-token") as info:
                admin.request("load_model", path="first.safetensors")
            assert info.value.code == "not_allowed"
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def _local_addresses() -> list[str]:
    """This machine's IPv4 addresses (those a UDP socket would use to reach somewhere; no packet is sent)."""
    found = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("10.255.255.255", 1))
            found.append(probe.getsockname()[0])
        except OSError:
            pass
    return found


def test_environments_are_capped_across_sessions(tmp_path: Path) -> None:
    thread = ServerThread(SimulatorServer(max_environments=5))
    address = thread.start()
    try:
        first, second = Client(*address, name="first"), Client(*address, name="second")
        first.request("reset_many", task="reach_flag", seeds=[1, 2, 3, 4])
        with pytest.raises(ProtocolError, match="holds 4 environments and may hold 5") as info:
            second.request("reset_many", task="reach_flag", seeds=[5, 6])
        assert info.value.code == "overloaded"
        second.request("reset", task="reach_flag", seed=7)  # the fifth
        first.request("reset_many", task="reach_flag", seeds=[1, 2])  # a smaller vector frees two
        second.request("reset_many", task="reach_flag", seeds=[5, 6])
        first.close()
        second.close()
    finally:
        thread.stop()


@pytest.mark.timeout(120)
def test_a_simulator_gives_back_the_memory_of_closed_sessions() -> None:
    child = start_simulator()
    proc = child.process
    try:
        host, port = child.address.rsplit(":", 1)
        with Client(host, int(port)) as warm:  # textures and caches, which stay
            for task in ("reach_flag", "follow_line", "reach_correct_object", "eat_disks"):
                warm.request("reset_many", task=task, seeds=[1])
        base = rss_mb(proc.pid)
        clients = [Client(host, int(port), name=f"c{i}") for i in range(40)]
        for i, client in enumerate(clients):
            client.request("reset_many", task="eat_disks", seeds=list(range(i * 10, i * 10 + 10)))
        held = rss_mb(proc.pid)
        assert held - base > 100, (base, held)  # 400 environments
        for client in clients:
            client.close()
        deadline = time.monotonic() + 10
        while rss_mb(proc.pid) > base + 0.3 * (held - base) and time.monotonic() < deadline:
            time.sleep(0.2)
        after = rss_mb(proc.pid)
        assert after <= base + 0.3 * (held - base), f"RSS {base:.0f} MB → {held:.0f} MB held → {after:.0f} MB closed"
    finally:
        stop_process(proc)


def test_the_agents_timeout_is_configurable_and_its_message_names_the_server_and_op(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from agent_client.links import PredictorLink

    # a listener that accepts and never answers: the hello itself times out
    with socket.create_server(("127.0.0.1", 0)) as silent:
        monkeypatch.setenv("ACTIVENAV_TIMEOUT", "0.3")
        says = r"no reply to 'hello' from the predictor at 127\.0\.0\.1:\d+ within 0\.3"
        with pytest.raises(TimeoutError, match=says):
            PredictorLink(f"127.0.0.1:{silent.getsockname()[1]}")


def test_a_resumed_data_set_drops_the_leftovers_of_an_interrupted_write(tmp_path: Path) -> None:
    from protocol.dataset import DatasetWriter, load_dataset

    with DatasetWriter(tmp_path, action_names=("forward",), frame_shape=(4, 4, 3), shard_size=2) as writer:
        for step in range(3):
            writer.add(np.zeros((4, 4, 3), np.uint8), 0, task="t", source="demo", seed=0, episode=0, step=step)
    (tmp_path / ".shard-00009.npz.abc123.tmp").write_bytes(b"half a shard")
    (tmp_path / ".manifest.json.xyz.tmp").write_bytes(b"{")
    with DatasetWriter(tmp_path, action_names=("forward",), frame_shape=(4, 4, 3), resume=True):
        pass
    assert not list(tmp_path.glob(".*.tmp"))
    assert len(load_dataset(tmp_path)[0].actions) == 3


def test_the_soak_command_plays_and_samples_both_servers(capsys: pytest.CaptureFixture) -> None:
    from agent_client.cli import main as agent_main

    assert agent_main(["soak", "--minutes", "0.1", "--agents", "2"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["errors"] == 0 and result["frames"] > 0 and result["step_ms"]["p50"] is not None
    assert set(result["memory"]) == {"simulator", "predictor"} and result["memory"]["simulator"]["min_mb"] > 10


@pytest.mark.timeout(120)
def test_pipelined_big_messages_whose_replies_go_unread_do_not_grow_the_server() -> None:
    child = start_simulator()
    proc = child.process
    try:
        host, port = child.address.rsplit(":", 1)
        address = (host, int(port))
        sock = raw(address)
        send_message(sock, {"id": 1, "op": "reset", "task": "reach_flag", "seed": 1})
        recv_message(sock)
        base = rss_mb(proc.pid)
        # 100 requests of 7 MiB, each asking for a 3 MB picture, and not one reply read
        body = msgpack.packb({"id": 2, "op": "render_top", "size": 1024, "pad": b"\0" * (7 * 2**20)})
        message = struct.pack(">I", len(body)) + body
        sock.settimeout(0.5)
        sent = 0
        deadline = time.monotonic() + 20
        while sent < 100 and time.monotonic() < deadline:
            try:
                sock.sendall(message)
                sent += 1
            except TimeoutError:  # the server stopped reading us: back-pressure, as it should
                break
        peak = rss_mb(proc.pid)
        assert sent < 100, "the server read 700 MiB from a client that reads no replies"
        assert peak - base < 200, f"RSS {base:.0f} → {peak:.0f} MB after {sent} messages of 7 MiB"
        still = Client(*address, name="bystander")
        assert still.request("reset", task="reach_flag", seed=2)["info"]["frames"] == 0
        still.close()
        sock.close()
    finally:
        stop_process(proc)


def test_connections_paused_for_the_servers_queue_limit_are_woken_again(monkeypatch: pytest.MonkeyPatch) -> None:
    import protocol.server

    monkeypatch.setattr(protocol.server, "MAX_SERVER_QUEUED_BYTES", 2 * 2**20)  # all connections together
    thread, address = toy(idle_timeout=30.0)
    try:
        # a nap holds each connection's queue while 29 requests of 512 KiB pile up behind it: 15 MiB a client
        nap = msgpack.packb({"id": 1, "op": "nap", "seconds": 0.3})
        body = msgpack.packb({"id": 2, "op": "spin", "ms": 1, "pad": b"\0" * 2**19})
        burst = struct.pack(">I", len(nap)) + nap + (struct.pack(">I", len(body)) + body) * 29
        socks = [raw(address) for _ in range(3)]
        writers = [threading.Thread(target=s.sendall, args=(burst,)) for s in socks]
        for w in writers:
            w.start()
        for s in socks:  # every request is answered: paused connections were resumed, none is stuck
            for _ in range(30):
                assert recv_message(s)["ok"]
        for w in writers:
            w.join(timeout=30)
        assert thread.server.queued_bytes == 0
        assert thread.server.counters["paused_for_server_queue"] > 0  # the limit was reached, and recovered from
        for s in socks:
            s.close()
    finally:
        thread.stop()
