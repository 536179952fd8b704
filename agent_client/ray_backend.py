"""`--ray auto|ADDRESS|local`: the servers and the agents on a Ray cluster (the `ray` extra; docs/deployment.md).

- **Servers are actors.** Each runs the server's own command (`simulator-server serve`, `prediction-server
  serve`) as a child process on its node, bound to the node's address, so nothing of the servers, and no
  torch, is imported here; the driver learns their addresses from the actors, not from a list typed by hand.
  The model file travels through Ray's object store to the predictor's node. Resources are declared: CPUs
  per simulator, CPUs (or a GPU) for the predictor. TLS and access-token settings of the driver's environment
  (`protocol.security`) go to every actor, so the servers and agents speak as they would here.
- **Agents are tasks.** Each plays a chunk of rounds (or collection episodes), the same lock-step code as
  here, against a simulator actor and the predictor, and returns the rounds' infos (or the episodes). The
  driver hands out the chunks by seed and writes the results in round (episode) order, so the summary and
  the per-round records of an evaluation, and the data set of a collection, are those of the local run.

`auto` joins the cluster `$RAY_ADDRESS` names (as `ray.init(address="auto")`), an address joins that one,
and `local` starts a private one on this machine. Without `--ray` nothing imports `ray`.
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext, suppress
from dataclasses import dataclass, field
from typing import Any

from agent_client.lockstep import Episode, play_rounds, record_rounds
from agent_client.policy import Policy
from protocol.server import CONTROL_TOKEN_ENV

FORWARDED_ENV = (
    "ACTIVENAV_TLS_CERT", "ACTIVENAV_TLS_KEY", "ACTIVENAV_TLS_CA", "ACTIVENAV_TLS", "ACTIVENAV_ACCESS_TOKEN",
    "ACTIVENAV_CONTROL_TOKEN", "ACTIVENAV_TIMEOUT", "ACTIVENAV_IMPORT",
)  # fmt: skip
"""The driver's settings every actor and task gets (`protocol.security`, the timeout, plug-in imports)."""


@dataclass
class Resources:
    """What each part declares to Ray's scheduler."""

    simulator_cpus: float = 1.0
    predictor_cpus: float = 1.0
    predictor_gpus: float = 0.0  # 1 on a cluster with GPUs: the predictor then serves on one (--device auto)
    agent_cpus: float = 0.5  # an agent mostly waits on the servers


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs the ray extra: pip install -e '.[ray]'") from None
    return ray


class _Server:
    """A Ray actor that runs one server command on its node until stopped."""

    def __init__(self, module: str, argv: list[str], files: dict[str, bytes]) -> None:
        import ray

        self.folder = tempfile.mkdtemp(prefix="activenav-")
        for name, data in files.items():  # a model file from the object store
            with open(os.path.join(self.folder, name), "wb") as fh:
                fh.write(data)
        host = ray.util.get_node_ip_address()
        command = [sys.executable, "-m", module, "serve", "--host", host, "--port", "0", *argv]
        self.process = subprocess.Popen(command, cwd=self.folder, stdout=subprocess.PIPE, text=True)
        assert self.process.stdout is not None
        line = self.process.stdout.readline()
        if not line.startswith("listening on "):
            self.process.kill()
            raise RuntimeError(f"{module} serve did not start on {host}: {line!r}")
        self.address = line.split()[-1]

    def where(self) -> str:
        return self.address

    def stop(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()


def _play(sim: str, predictor: str, task: str, jobs: list[tuple[int, int]], limit: int, teacher: str,
          teacher_rounds: bool, policy: Policy) -> tuple[list[Any], int]:  # fmt: skip
    """A Ray task: `play_rounds` of `jobs` as one lock-step vector; what it handed to `done`, and its frames."""
    from agent_client.links import PredictorLink, SimVecLink

    queue, finished = list(jobs), []
    link, pred = SimVecLink(sim, name="ray-agent"), PredictorLink(predictor, name="ray-agent")
    try:
        frames = play_rounds(link, pred, task, lambda: queue.pop(0) if queue else None,
                             lambda *args: finished.append(args), slots=len(jobs), time_limit=limit,
                             teacher=teacher, teacher_rounds=teacher_rounds, policy=policy)  # fmt: skip
    finally:
        link.close()
        pred.close()
    return finished, frames


def _warm() -> None:
    """A Ray task that imports what an agent task does, so the agents' worker processes are ready (their
    imports take about a second) before the first round is handed out."""
    import agent_client.links
    import agent_client.lockstep  # noqa: F401


def _record(sim: str, task: str, seed: int, indices: list[int], options: dict[str, Any]) -> list[Episode]:
    """A Ray task: the teacher's episodes `indices` of a collection with `seed`, as `record_rounds` plays them."""
    from agent_client.links import SimVecLink

    queue, episodes = list(indices), []
    link = SimVecLink(sim, name="ray-collector")
    try:
        record_rounds(link, task, lambda: queue.pop(0) if queue else None, seed, episodes.append,
                      slots=len(indices), **options)  # fmt: skip
    finally:
        link.close()
    return sorted(episodes, key=lambda e: e.index)


@dataclass
class Cluster:
    """Servers started on a Ray cluster (`cluster()`): their addresses, and how to play on it."""

    ray: Any
    resources: Resources
    simulators: list[str] = field(default_factory=list)
    predictor: str | None = None
    actors: list[Any] = field(default_factory=list)

    def start(self, module: str, argv: list[str], files: dict[str, bytes], cpus: float, gpus: float = 0.0) -> str:
        """Run `python -m module serve ...argv` in an actor (with `files` written into its folder); its address."""
        actor = self.ray.remote(_Server).options(num_cpus=cpus, num_gpus=gpus).remote(module, argv, files)
        self.actors.append(actor)
        return self.ray.get(actor.where.remote())

    def start_simulators(self, count: int, argv: list[str] | None = None) -> list[str]:
        """`count` simulator actors (in parallel); their addresses, also added to `simulators`."""
        # spread over the nodes: each simulator a node's cores
        options = {"num_cpus": self.resources.simulator_cpus, "scheduling_strategy": "SPREAD"}
        actors = [self.ray.remote(_Server).options(**options).remote("simulator_server.cli", argv or [], {})
                  for _ in range(count)]  # fmt: skip
        self.actors += actors
        addresses = self.ray.get([a.where.remote() for a in actors])
        self.simulators += addresses
        return addresses

    def start_predictor(self, model: str, argv: list[str] | None = None, models_dir: str | None = None) -> str:
        """A predictor actor serving `model`: its bytes through the object store, or, with `models_dir` (a
        folder every node mounts at the same path), read there, where its hot swaps read too."""
        argv = list(argv or [])
        if "--model-control" in argv:  # bound beyond loopback, a swap needs a token: one for this run if none
            token = os.environ.setdefault(CONTROL_TOKEN_ENV, secrets.token_hex(16))  # what our links send
            argv += ["--control-token", token]
        if self.resources.predictor_gpus:
            argv += ["--device", "auto"]
        if models_dir is None:
            files = {os.path.basename(model): open(model, "rb").read()}  # noqa: SIM115 - read whole, at once
            argv = ["--model", os.path.basename(model), *argv]
        else:
            files, argv = {}, ["--model", os.path.abspath(model), "--models-dir", os.path.abspath(models_dir), *argv]
        self.predictor = self.start("prediction_server.cli", argv, files, self.resources.predictor_cpus,
                                    self.resources.predictor_gpus)  # fmt: skip
        return self.predictor

    def round_players(self, task: str, *, teacher: str, teacher_rounds: bool, policy: Policy,
                      per_simulator: int = 2) -> list[Any]:  # fmt: skip
        """`evaluate(players=...)`: `per_simulator` agent tasks in flight per simulator actor."""
        assert self.predictor is not None, "an evaluation needs a predictor"
        remote = self.ray.remote(num_cpus=self.resources.agent_cpus, max_retries=2)(_play)
        sims = [s for s in self.simulators for _ in range(per_simulator)]

        def player(sim: str) -> Any:
            def play(jobs: list[tuple[int, int]], limit: int) -> tuple[list[Any], int]:
                return self.ray.get(remote.remote(sim, self.predictor, task, jobs, limit, teacher, teacher_rounds,
                                                  policy))  # fmt: skip

            return play

        return [player(sim) for sim in sims]

    def episode_players(self, task: str, seed: int, options: dict[str, Any], per_simulator: int = 2) -> list[Any]:
        """`collect(players=...)`: `per_simulator` collector tasks in flight per simulator actor."""
        remote = self.ray.remote(num_cpus=self.resources.agent_cpus, max_retries=2)(_record)
        sims = [s for s in self.simulators for _ in range(per_simulator)]

        def player(sim: str) -> Any:
            return lambda indices: self.ray.get(remote.remote(sim, task, seed, indices, options))

        return [player(sim) for sim in sims]

    def stop(self) -> None:
        """Stop every server actor."""
        for actor in self.actors:
            with suppress(Exception):  # a dead actor's server died with it
                self.ray.get(actor.stop.remote(), timeout=20)
            self.ray.kill(actor)
        self.actors.clear()


@contextmanager
def cluster(address: str, *, simulators: int = 1, model: str | None = None, predictor_args: list[str] | None = None,
            resources: Resources | None = None, local_cpus: int | None = None) -> Iterator[Cluster]:  # fmt: skip
    """Join (or start, for `local`) a Ray cluster, start `simulators` simulator actors and, with `model`, a
    predictor actor serving it; yield their addresses; stop them (and a cluster started here) afterwards."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        runtime_env = {"env_vars": env} if env else None
        if address == "local":  # logical CPUs: a simulator, the predictor and two agents fit on any machine
            cpus = local_cpus or max(4, os.cpu_count() or 1)
            ray.init(address="local", num_cpus=cpus, include_dashboard=False, log_to_driver=False,
                     runtime_env=runtime_env)  # fmt: skip
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
    servers = Cluster(ray, resources or Resources())
    try:
        # the agents' workers start (and import) while the servers do
        warm = ray.remote(num_cpus=servers.resources.agent_cpus)(_warm)
        warming = [warm.remote() for _ in range(2 * max(simulators, 1))]
        if simulators:
            servers.start_simulators(simulators)
        if model is not None:
            servers.start_predictor(model, predictor_args)
        ray.get(warming)
        yield servers
    finally:
        servers.stop()
        if started:
            ray.shutdown()


def overhead(task: str = "follow_line", rounds: int = 24, frames: int = 2000, agents: int = 16) -> dict[str, Any]:
    """The Ray backend's cost on one node (BENCHMARKS.md): the same evaluation and collection run locally
    (servers started here, lock-step vectors in this process) and with `--ray local` (servers as actors,
    agents as tasks), wall time each, with and without starting the servers or the cluster."""
    import tempfile
    import time

    from agent_client.collect import collect
    from agent_client.demo import shipped_model
    from agent_client.evaluate import evaluate
    from agent_client.launcher import Stack
    from agent_client.policy import ARGMAX
    from agent_client.seeds import EVAL, TRAIN

    model = shipped_model(task)
    out: dict[str, Any] = {"task": task, "rounds": rounds, "frames": frames, "agents": agents}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("local", "ray"):
            t0 = time.perf_counter()
            with nullcontext() if mode == "local" else cluster("local", model=model) as c:
                stack = Stack(model).start() if c is None else None
                try:
                    sims = [stack.simulator] if stack else c.simulators
                    predictor = stack.predictor if stack else c.predictor
                    ready = time.perf_counter()
                    kw = {} if c is None else {"players": c.round_players(task, teacher="memory", teacher_rounds=True,
                                                                          policy=ARGMAX)}  # fmt: skip
                    evaluate(sims, predictor, task=task, rounds=rounds, seed=EVAL.start, agents=agents,
                             progress=False, **kw)  # fmt: skip
                    evaluated = time.perf_counter()
                    kw = {} if c is None else {"players": c.episode_players(task, TRAIN.start, {})}
                    collect(sims, task=task, frames=frames, seed=TRAIN.start, out=os.path.join(tmp, mode),
                            agents=agents, progress=False, **kw)  # fmt: skip
                    collected = time.perf_counter()
                finally:
                    if stack:
                        stack.stop()
            out[mode] = {"start_s": ready - t0, "evaluate_s": evaluated - ready, "collect_s": collected - evaluated,
                         "total_s": time.perf_counter() - t0}  # fmt: skip
    for phase in ("evaluate_s", "collect_s", "total_s"):
        out[f"ray_over_local_{phase[:-2]}"] = out["ray"][phase] / out["local"][phase]
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(overhead(), indent=1))
