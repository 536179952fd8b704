"""A task of one's own, as a user writes it (`examples/custom_task.py`, a file of its own): registered, listed by
the server, playable, made by gym.make, served by `serve --import`, collected, trained and evaluated."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import pytest

from protocol import Client
from protocol.thread import ServerThread
from simulator_server import TASKS, register_task
from simulator_server.server import SimulatorServer

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture
def registered() -> Iterator[tuple[str, type]]:
    """The example imported as a user would (`import custom_task` registers it): its Gymnasium id and task class;
    unregistered afterwards, so that other tests (and their subprocesses) see the four built-in tasks."""
    spec = importlib.util.spec_from_file_location("custom_task", EXAMPLES / "custom_task.py")
    assert spec and spec.loader
    module = sys.modules["custom_task"] = importlib.util.module_from_spec(spec)  # its dataclasses look it up there
    spec.loader.exec_module(module)
    task = module.ReachCentre
    yield gym_id(task), task
    del TASKS[task.name], gym.registry[gym_id(task)], sys.modules["custom_task"]


def gym_id(task: type) -> str:
    return f"ActiveNav/{task.gym_name}-v1"


def test_a_fifth_task_is_listed_resettable_playable_and_made_by_gym(registered: tuple[str, type]) -> None:
    env_id, ReachCentre = registered
    assert env_id == "ActiveNav/ReachCentre-v1" and TASKS["reach_centre"] is ReachCentre
    env = gym.make(env_id, label=True)
    assert "middle of the room" in type(env.unwrapped).__doc__
    _, info = env.reset(seed=1)
    for _ in range(ReachCentre.time_limit):
        _, _, terminated, truncated, info = env.step(info["teacher_action"])
        if terminated or truncated:
            break
    assert terminated and info["is_success"] and info["events"] == ["reached_centre"]
    with ServerThread(SimulatorServer()) as (host, port), Client(host, port, name="t") as client:
        listed = {t["name"]: t for t in client.request("list_tasks")["tasks"]}
        assert listed["reach_centre"]["time_limit"] == 600
        assert listed["reach_centre"]["gym_id"] == env_id
        reply = client.request("reset", task="reach_centre", seed=1, label=True)
        assert client.request("step", action=reply["info"]["teacher_action"])["info"]["frames"] == 1


def test_task_params_are_overridable_and_unknown_ones_are_an_error(registered: tuple[str, type]) -> None:
    _, ReachCentre = registered
    from simulator_server.config import WorldConfig, replace_nested
    from simulator_server.env import NavigationEnv

    env = NavigationEnv(
        "reach_centre", config=replace_nested(WorldConfig(), task={"params": {"reach_centre": {"where": 0.25}}})
    )
    env.reset(seed=0)
    x0, _, x1, _ = env.world.room.bounds
    assert env.task.flag.position[0] == pytest.approx(x0 + 0.25 * (x1 - x0))
    bad = replace_nested(WorldConfig(), task={"params": {"reach_centre": {"colour": 1}}})
    with pytest.raises(ValueError, match=r"unknown reach_centre parameters \['colour'\]"):
        NavigationEnv("reach_centre", config=bad).reset(seed=0)
    with pytest.raises(ValueError, match="taken"):
        register_task(type("Impostor", (ReachCentre,), {}))


def test_a_task_of_ones_own_is_served_over_tcp_by_import_and_collected(tmp_path: Path) -> None:
    # the example's module, registered when `serve --import` imports it (run from examples/, as its docstring says)
    serve = [sys.executable, "-m", "simulator_server.cli", "serve", "--import", "custom_task", "--workers", "2"]
    server = subprocess.Popen(serve, cwd=EXAMPLES, stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        address = server.stdout.readline().split()[-1]
        host, port = address.rsplit(":", 1)
        with Client(host, int(port), name="stranger") as client:
            assert "reach_centre" in {t["name"] for t in client.request("list_tasks")["tasks"]}
        done = subprocess.run([sys.executable, "-m", "agent_client.cli", "collect", "--task", "reach_centre",
                               "--frames", "30", "--agents", "2", "--sim", address, "--out", str(tmp_path / "d")],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout.strip().splitlines()[-1])["samples"] >= 30
    finally:
        server.terminate()
        server.wait(timeout=10)
    refused = subprocess.run([sys.executable, "-m", "simulator_server.cli", "serve", "--import", "no_such_tasks"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert refused.returncode == 1 and "--import no_such_tasks: ModuleNotFoundError" in refused.stderr


def test_the_example_task_is_collected_trained_and_evaluated_through_the_launcher(tmp_path: Path) -> None:
    def run(*argv: str) -> dict:
        done = subprocess.run([sys.executable, "-m", *argv], cwd=EXAMPLES, capture_output=True, text=True,
                              timeout=200)  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    data, model = tmp_path / "centre", tmp_path / "centre.safetensors"
    collected = run("agent_client.cli", "collect", "--task", "reach_centre", "--import", "custom_task", "--frames",
                    "200", "--agents", "4", "--keep", "0.5", "--out", str(data))  # fmt: skip
    assert collected["samples"] >= 200
    run("prediction_server.cli", "train", "--data", str(data), "--network", "small_cnn", "--epochs", "1", "--quiet",
        "--out", str(model))  # fmt: skip
    summary = run("agent_client.cli", "evaluate", "--task", "reach_centre", "--import", "custom_task", "--model",
                  str(model), "--rounds", "4", "--agents", "2", "--time-limit-fraction", "0.1", "--out",
                  str(tmp_path / "rounds.jsonl"))  # fmt: skip
    assert summary["task"] == "reach_centre" and summary["rounds"] == 4 and summary["teacher_success_rate"] is not None
