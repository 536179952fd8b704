"""The Ray backend (the `ray` extra) on a local two-node cluster: an evaluation plays the rounds the local run
plays, a collection writes the same data set, and the command line's `--ray ADDRESS` runs an evaluation there
(`--ray local`, which starts a cluster of its own, is `tests/test_reproduce.py`'s). Skipped without ray."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

ray = pytest.importorskip("ray")
from ray.cluster_utils import Cluster  # noqa: E402

from agent_client.cli import main as agent_main  # noqa: E402
from agent_client.collect import collect  # noqa: E402
from agent_client.evaluate import evaluate, load_records  # noqa: E402
from agent_client.launcher import Stack  # noqa: E402
from agent_client.ray_backend import Resources, cluster  # noqa: E402
from protocol.dataset import load_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = str(ROOT / "models" / "follow_line.safetensors")
SMALL = Resources(simulator_cpus=0.5, predictor_cpus=0.5, agent_cpus=0.5)


@pytest.fixture(scope="module")
def two_nodes() -> Iterator[str]:
    """A Ray cluster of two nodes on this machine (a head and a worker, 2 logical CPUs each), joined."""
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
    nodes.add_node(num_cpus=2)
    ray.init(address=nodes.address, log_to_driver=False)
    yield nodes.address
    ray.shutdown()
    nodes.shutdown()


def rounds_of(path: Path) -> list[tuple]:
    return [(r.round, r.seed, r.success, r.frames, r.score, r.collisions, r.teacher_success, r.teacher_frames)
            for r in sorted(load_records(str(path)), key=lambda r: r.round)]  # fmt: skip


def test_an_evaluation_and_a_collection_on_two_nodes_are_the_local_ones(two_nodes: str, tmp_path: Path) -> None:
    with Stack(MODEL) as stack:
        evaluate([stack.simulator], stack.predictor, task="follow_line", rounds=5, seed=1_000_000, agents=2,
                 out=str(tmp_path / "local.jsonl"), progress=False)  # fmt: skip
        collect([stack.simulator], task="follow_line", frames=300, seed=0, out=str(tmp_path / "local"), agents=2,
                progress=False)  # fmt: skip
    with cluster(two_nodes, simulators=2, model=MODEL, resources=SMALL) as remote:
        assert len(set(remote.simulators)) == 2 and remote.predictor
        nodes = {a["Address"]["NodeID"] for a in ray.util.state.list_actors(filters=[("state", "=", "ALIVE")])
                 if a["class_name"] == "_Server"} if hasattr(ray.util, "state") else set()  # fmt: skip
        assert len(nodes) in (0, 2)  # the simulators spread over the two nodes (where Ray's state API tells)
        players = remote.round_players("follow_line", teacher="memory", teacher_rounds=True, policy=_argmax(),
                                       per_simulator=1)  # fmt: skip
        summary = evaluate(remote.simulators, remote.predictor, task="follow_line", rounds=5, seed=1_000_000,
                           agents=2, out=str(tmp_path / "ray.jsonl"), progress=False, players=players)  # fmt: skip
        episodes = remote.episode_players("follow_line", 0, {"teacher": "memory"}, per_simulator=1)
        collect(remote.simulators, task="follow_line", frames=300, seed=0, out=str(tmp_path / "ray"), agents=2,
                progress=False, players=episodes)  # fmt: skip
    assert summary["rounds"] == 5
    assert rounds_of(tmp_path / "ray.jsonl") == rounds_of(tmp_path / "local.jsonl")
    (ours, _), (theirs, _) = load_dataset(tmp_path / "ray"), load_dataset(tmp_path / "local")
    assert len(ours) == len(theirs) >= 300
    for name in ("frames", "actions", "seed", "episode", "step"):
        np.testing.assert_array_equal(getattr(ours, name), getattr(theirs, name))
    shards = [json.loads((tmp_path / d / "manifest.json").read_text())["shards"] for d in ("ray", "local")]
    assert shards[0] == shards[1]  # the same files, hashes included


def test_the_command_line_evaluates_on_a_ray_cluster(two_nodes: str, tmp_path: Path) -> None:
    out = tmp_path / "eval.jsonl"
    assert agent_main(["evaluate", "--task", "follow_line", "--rounds", "3", "--agents", "2", "--ray", two_nodes,
                       "--out", str(out), "--json", str(tmp_path / "summary.json")]) == 0  # fmt: skip
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["rounds"] == 3 and [r[0] for r in rounds_of(out)] == [0, 1, 2]
    assert ray.is_initialized()  # a cluster it joined (not one it started) stays up


def _argmax():
    from agent_client.policy import ARGMAX

    return ARGMAX
