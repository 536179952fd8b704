"""The simulator over real TCP: ops, equality with in-process frames, bad input, many sessions, workers."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest

from protocol import Client, ErrorCode, ProtocolError, decode_image
from protocol.thread import ServerThread
from simulator_server.config import ACTIONS
from simulator_server.env import NavigationEnv
from simulator_server.server import SimulatorServer
from simulator_server.tasks import TASKS


@pytest.fixture(scope="module")
def sim() -> Iterator[tuple[str, int]]:
    thread = ServerThread(SimulatorServer())
    yield thread.start()
    thread.stop()


def test_list_tasks(sim: tuple[str, int]) -> None:
    with Client(*sim, expect="simulator") as client:
        reply = client.request("list_tasks")
    assert {t["name"] for t in reply["tasks"]} == {"reach_flag", "follow_line", "reach_correct_object", "eat_disks"}
    assert reply["actions"] == list(ACTIONS) and reply["frame"]["shape"] == [90, 120, 3]
    assert all(t["time_limit"] > 0 for t in reply["tasks"])


def test_frames_over_tcp_equal_in_process_frames(sim: tuple[str, int]) -> None:
    env = NavigationEnv("reach_correct_object")
    local, _ = env.reset(seed=21, options={"label": True})
    with Client(*sim) as client:
        reply = client.request("reset", task="reach_correct_object", seed=21, label=True)
        np.testing.assert_array_equal(decode_image(reply["frame"], shape=(90, 120, 3)), local)
        action = reply["info"]["teacher_action"]
        for _ in range(40):
            local, reward, terminated, truncated, info = env.step(ACTIONS.index(action))
            reply = client.request("step", action=action)
            np.testing.assert_array_equal(decode_image(reply["frame"]), local)
            assert reply["reward"] == reward and reply["info"]["pose"] == info["pose"]
            if terminated or truncated:
                break
            assert client.request("teacher")["action"] == reply["info"]["teacher_action"]
            action = reply["info"]["teacher_action"]
        top = decode_image(client.request("render_top", size=128)["image"])
        assert top.ndim == 3 and max(top.shape[:2]) <= 128


@pytest.mark.parametrize(
    ("op", "fields", "code"),
    [
        ("reset", {"task": "fly_to_the_moon", "seed": 1}, ErrorCode.NOT_FOUND),
        ("reset", {"task": "reach_flag", "seed": -1}, ErrorCode.BAD_ARGUMENT),
        ("reset", {"task": "reach_flag", "seed": "one"}, ErrorCode.BAD_ARGUMENT),
        ("reset", {"task": "reach_flag", "seed": 1, "teacher": "psychic"}, ErrorCode.BAD_ARGUMENT),
        ("reset", {"task": "reach_flag", "seed": 1, "time_limit": 0}, ErrorCode.BAD_ARGUMENT),
        ("reset", {"task": "reach_flag", "seed": 1, "label": True, "goal": "yes"}, ErrorCode.BAD_ARGUMENT),
        ("reset", {"seed": 1}, ErrorCode.BAD_ARGUMENT),
        ("step", {"action": "forward"}, ErrorCode.NOT_READY),
        ("teacher", {}, ErrorCode.NOT_READY),
        ("render_top", {}, ErrorCode.NOT_READY),
    ],
)
def test_bad_input_gets_typed_errors_and_the_session_goes_on(
    sim: tuple[str, int], op: str, fields: dict, code: str
) -> None:
    with Client(*sim) as client:
        with pytest.raises(ProtocolError) as info:
            client.request(op, **fields)
        assert info.value.code == code and info.value.message
        client.request("reset", task="reach_flag", seed=1)
        assert client.request("step", action="turn_left")["info"]["frames"] == 1


def test_unknown_action_and_step_after_the_end(sim: tuple[str, int]) -> None:
    with Client(*sim) as client:
        client.request("reset", task="reach_flag", seed=3, time_limit=2)
        with pytest.raises(ProtocolError) as info:
            client.request("step", action="jump")
        assert info.value.code == ErrorCode.BAD_ARGUMENT and "turn_left" in info.value.message
        client.request("step", action="forward")
        assert client.request("step", action="forward")["truncated"] is True
        with pytest.raises(ProtocolError) as info:
            client.request("step", action="forward")
        assert info.value.code == ErrorCode.EPISODE_OVER
        assert client.request("reset", task="eat_disks", seed=3)["time_limit"] > 0


def test_many_sessions_are_independent(sim: tuple[str, int]) -> None:
    clients = [Client(*sim, name=f"agent{i}") for i in range(16)]
    try:
        firsts = [decode_image(c.request("reset", task="reach_flag", seed=i % 4)["frame"]).copy()
                  for i, c in enumerate(clients)]  # fmt: skip
        for i, client in enumerate(clients):
            np.testing.assert_array_equal(firsts[i], firsts[i % 4])
            for _ in range(5):
                client.request("step", action="turn_left")
        poses = [c.request("step", action="turn_right")["info"]["frames"] for c in clients]
        assert poses == [6] * 16
    finally:
        for client in clients:
            client.close()


def test_serve_with_two_workers_on_one_port() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "simulator_server.cli", "serve", "--port", "0", "--workers", "2",
         "--time-limit", "follow_line=3"],
        stdout=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:")
        port = int(line.rsplit(":", 1)[1])
        clients = [Client("127.0.0.1", port) for _ in range(6)]
        for client in clients:  # each worker plays with the time limit given to the command
            limits = {t["name"]: t["time_limit"] for t in client.request("list_tasks")["tasks"]}
            assert limits["follow_line"] == 3 and limits["reach_flag"] == TASKS["reach_flag"].time_limit
            assert client.request("reset", task="follow_line", seed=5)["time_limit"] == 3
            steps = [client.request("step", action="forward") for _ in range(3)]
            assert [s["truncated"] for s in steps] == [False, False, True]
            assert client.request("reset", task="reach_flag", seed=5)["info"]["frames"] == 0
            client.close()
        # a second group on the same port is refused, with one clear line (SO_REUSEPORT would have let it in)
        second = subprocess.run([sys.executable, "-m", "simulator_server.cli", "serve", "--port", str(port),
                                 "--workers", "2"], capture_output=True, text=True, timeout=30)  # fmt: skip
        assert second.returncode == 1 and f"cannot serve on 127.0.0.1:{port}" in second.stderr
        assert "in use" in second.stderr and second.stdout == ""
        proc.terminate()
        assert proc.wait(timeout=15) == 0
    finally:
        proc.kill()


def test_a_vector_session_equals_independent_environments(sim: tuple[str, int]) -> None:
    seeds = [5, 6, 7]
    local = [NavigationEnv("follow_line", label=True) for _ in seeds]
    expected = [env.reset(seed=s)[0] for env, s in zip(local, seeds, strict=True)]
    with Client(*sim) as client:
        reply = client.request("reset_many", task="follow_line", seeds=seeds, label=True)
        frames = decode_image(reply["frames"], shape=(3, 90, 120, 3))
        np.testing.assert_array_equal(frames, np.stack(expected))
        labels = [info["teacher_action"] for info in reply["infos"]]
        done = [False] * 3
        for _ in range(300):
            actions = [None if d else label for d, label in zip(done, labels, strict=True)]
            reply = client.request("step_many", actions=actions)
            frames = decode_image(reply["frames"], shape=(3, 90, 120, 3))
            for i, env in enumerate(local):
                if actions[i] is None:
                    assert reply["infos"][i] is None and reply["rewards"][i] is None
                    continue
                frame, reward, terminated, truncated, info = env.step(ACTIONS.index(actions[i]))
                np.testing.assert_array_equal(frames[i], frame)
                assert reply["rewards"][i] == reward and reply["terminated"][i] == terminated
                assert reply["infos"][i]["frames"] == info["frames"]
                done[i] = terminated or truncated
                labels[i] = reply["infos"][i].get("teacher_action")
            if all(done):
                break
        assert all(done)
        # restart one environment only; stepping a finished one is refused and steps nothing
        reply = client.request("reset_many", task="follow_line", seeds=[9], indices=[1], label=True)
        with pytest.raises(ProtocolError) as caught:
            client.request("step_many", actions=["forward", "forward", "forward"])
        assert caught.value.code == ErrorCode.EPISODE_OVER
        reply = client.request("step_many", actions=[None, "forward", None])
        assert reply["infos"][1]["frames"] == 1  # the refused message did not step it
        reply = client.request("step_many", actions=[None, None, None])  # nothing to step: the frames as they are
        assert reply["infos"] == [None, None, None] and decode_image(reply["frames"]).shape == (3, 90, 120, 3)


@pytest.mark.parametrize(
    ("op", "fields", "code"),
    [
        ("step_many", {"actions": ["forward"]}, ErrorCode.NOT_READY),
        ("reset_many", {"task": "fly", "seeds": [1]}, ErrorCode.NOT_FOUND),
        ("reset_many", {"task": "reach_flag", "seeds": []}, ErrorCode.BAD_ARGUMENT),
        ("reset_many", {"task": "reach_flag", "seeds": list(range(65))}, ErrorCode.BAD_ARGUMENT),
        ("reset_many", {"task": "reach_flag", "seeds": [1, -2]}, ErrorCode.BAD_ARGUMENT),
        ("reset_many", {"task": "reach_flag", "seeds": [1], "indices": [3]}, ErrorCode.BAD_ARGUMENT),
    ],
)
def test_bad_vector_requests_are_clear_errors(sim: tuple[str, int], op: str, fields: dict, code: ErrorCode) -> None:
    with Client(*sim) as client:
        with pytest.raises(ProtocolError) as caught:
            client.request(op, **fields)
        assert caught.value.code == code
        client.request("reset_many", task="reach_flag", seeds=[1, 2])
        for actions in (["forward"], ["fly", "forward"], "forward"):
            with pytest.raises(ProtocolError) as caught:
                client.request("step_many", actions=actions)
            assert caught.value.code == ErrorCode.BAD_ARGUMENT
        assert len(client.request("step_many", actions=["forward", "turn_left"])["infos"]) == 2  # still serving
