"""A task of one's own: defined here alone, registered, listed by the server, playable, and made by gym.make."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from protocol import Client
from protocol.thread import ServerThread
from simulator_server import TASKS, register_task
from simulator_server.rooms import make_room
from simulator_server.server import SimulatorServer
from simulator_server.tasks import Outcome, Target, Task


class ReachCentre(Task):
    """Walk to the flag in the middle of the room.

    | | |
    |---|---|
    | room | rectangle or L, sides 6–20 m |
    | success | within reach of the flag: +1, terminated |
    """

    name = "reach_centre"
    gym_name = "ReachCentre"
    time_limit = 600

    @dataclass(frozen=True)
    class Params:
        """Where the flag stands, as a fraction of the room's bounds."""

        where: float = 0.5

    def generate(self, rng: np.random.Generator) -> None:
        room = make_room(rng, self.config.room, allow_l=False)
        self.world.build(rng, room)
        x0, y0, x1, y1 = room.bounds
        w = self.params.where
        self.flag = self.world.add_object(
            "flag", np.array([x0 + w * (x1 - x0), y0 + w * (y1 - y0)]), 0.05, (220, 30, 30)
        )
        start = room.sample_point(rng, margin=0.6, avoid=[(self.flag.position, 2.0)])
        self.world.place_agent(start, rng.uniform(0, 2 * np.pi))

    def targets(self) -> list[Target]:
        return [Target(0, self.flag.position, 0.25)]

    def evaluate(self) -> Outcome:
        if self.reached(self.flag.position, self.flag.radius):
            return Outcome(1.0, terminated=True, success=True, events=["reached_centre"])
        return Outcome()


@pytest.fixture
def registered() -> Iterator[str]:
    env_id = register_task(ReachCentre)
    yield env_id
    del TASKS[ReachCentre.name]  # other tests (and their subprocesses) see the four built-in tasks
    del gym.registry[env_id]


def test_a_fifth_task_is_listed_resettable_playable_and_made_by_gym(registered: str) -> None:
    assert registered == "ActiveNav/ReachCentre-v1"
    env = gym.make(registered, label=True)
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
        assert listed["reach_centre"]["gym_id"] == registered
        reply = client.request("reset", task="reach_centre", seed=1, label=True)
        assert client.request("step", action=reply["info"]["teacher_action"])["info"]["frames"] == 1


def test_task_params_are_overridable_and_unknown_ones_are_an_error(registered: str) -> None:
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
    # the task in a module of the user's, as a stranger writes it, registered when `serve --import` imports it
    source = "\n".join(["from dataclasses import dataclass", "import numpy as np",
                        "from simulator_server import register_task", "from simulator_server.rooms import make_room",
                        "from simulator_server.tasks import Outcome, Target, Task", "", "",
                        inspect.getsource(ReachCentre), "", "register_task(ReachCentre)", ""])  # fmt: skip
    (tmp_path / "my_tasks.py").write_text(source)
    serve = [sys.executable, "-m", "simulator_server.cli", "serve", "--import", "my_tasks", "--workers", "2"]
    server = subprocess.Popen(serve, cwd=tmp_path, stdout=subprocess.PIPE, text=True)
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
    examples = Path(__file__).resolve().parents[1] / "examples"

    def run(*argv: str) -> dict:
        done = subprocess.run([sys.executable, "-m", *argv], cwd=examples, capture_output=True, text=True,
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
