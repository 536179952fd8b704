"""Shared fixtures: real servers on 127.0.0.1, port 0."""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

from protocol import Server, Session, decode_image, encode_image
from protocol.errors import bad_argument
from protocol.security import TLS_CA_ENV, server_context
from protocol.thread import ServerThread


def pytest_configure(config: pytest.Config) -> None:
    """Share the cores out among the pytest-xdist workers: set here, in the controller, before it starts them,
    the environment reaches each worker and every server or training process a worker starts, and torch runs
    its intra-op threads on that share. Left at torch's default (every core in every process) the threads of
    two workers and their servers contend, and small tests wait on each other's spinning threads (four
    training tests took 119 s so, 72 s with one thread each, on 2 cores). A value set outside is kept, and a
    run without workers (`-n 0`) keeps every core."""
    workers = getattr(config.option, "numprocesses", None)
    if "OMP_NUM_THREADS" not in os.environ and isinstance(workers, int) and workers > 1:
        os.environ["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))


# The files of the longest tests, longest first (`--durations=0` summed by file, 2026-12-22: 378, 214 and 200 s of
# the ~960 s in all): `--dist loadfile --no-loadscope-reorder` hands files out in this order, so the longest
# starts first instead of last (xdist's own order is by test count), and the short ones fill in at the end.
LONGEST_FIRST = ("test_reproduce.py", "test_train.py", "test_agent_e2e.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Run the files of `LONGEST_FIRST` first, in that order, the rest after them as collected."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


class ToyServer(Server):
    """A server with a few ops that exercise the base: echo an image, add, fail, sleep."""

    kind = "toy"

    def __init__(self, announce_naps: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.napping = threading.Event()  # set when a nap has begun: tests wait on it, not on a sleep
        self.announce_naps = announce_naps  # a server in another process says "napping" on stdout instead
        self.register("echo", self.echo)
        self.register("add", self.add)
        self.register("boom", self.boom)
        self.register("nap", self.nap)
        self.register("spin", self.spin)
        self.handled: list[str] = []  # the client name of every `spin`/`add`, in the order handled

    def spin(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        """Hold the event loop for `ms` milliseconds, as a heavy synchronous op (a reset) does."""
        until = time.perf_counter() + float(request.get("ms", 1)) / 1000
        while time.perf_counter() < until:
            pass
        self.handled.append(session.client or "?")
        return {}

    def echo(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        image = decode_image(request.get("image"), shape=(None, None, 3))
        return {"image": encode_image(image), "sum": int(image.sum(dtype="int64"))}

    def add(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        a, b = request.get("a"), request.get("b")
        if not isinstance(a, int) or not isinstance(b, int):
            raise bad_argument("a and b must be ints")
        self.handled.append(session.client or "?")
        return {"sum": a + b}

    def boom(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        raise RuntimeError("the handler fell over")

    async def nap(self, session: Session, request: dict[str, Any]) -> dict[str, Any]:
        self.napping.set()
        if self.announce_naps:
            print("napping", flush=True)
        await asyncio.sleep(float(request.get("seconds", 0.05)))
        return {"slept": True}


@dataclass(frozen=True)
class Certificates:
    """A certificate authority of the tests and a server certificate it signed for 127.0.0.1 and localhost,
    as PEM files; and a second authority that signed nothing of ours."""

    ca: str
    cert: str
    key: str
    other_ca: str


@pytest.fixture(scope="session")
def certificates(tmp_path_factory: pytest.TempPathFactory) -> Certificates:
    """TLS files for the tests (trustme, a dev dependency)."""
    trustme = pytest.importorskip("trustme")
    folder = tmp_path_factory.mktemp("tls")
    ca, other = trustme.CA(), trustme.CA()
    issued = ca.issue_cert("127.0.0.1", "localhost")
    paths = Certificates(*(str(folder / name) for name in ("ca.pem", "cert.pem", "key.pem", "other-ca.pem")))
    ca.cert_pem.write_to_path(paths.ca)
    issued.cert_chain_pems[0].write_to_path(paths.cert)
    issued.private_key_pem.write_to_path(paths.key)
    other.cert_pem.write_to_path(paths.other_ca)
    return paths


@pytest.fixture(params=["plaintext", "tls"])
def toy_server(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[str, int]]:
    """A running ToyServer's address, once in plaintext and once over TLS (then `$ACTIVENAV_TLS_CA` names its
    CA, so every client of the test speaks TLS to it, as a user configures it once)."""
    tls = None
    if request.param == "tls":
        files = request.getfixturevalue("certificates")
        monkeypatch.setenv(TLS_CA_ENV, files.ca)
        tls = server_context(files.cert, files.key)
    thread = ServerThread(ToyServer(idle_timeout=30.0, tls=tls))
    yield thread.start()
    thread.stop()
