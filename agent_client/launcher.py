"""Start the simulator and prediction servers as child processes, and stop them — no orphans, ever.

Each child is started with `python -m <server>.cli serve --port 0`; its first stdout line
`listening on HOST:PORT` gives the address, and a `hello` proves it answers. Children get
PR_SET_PDEATHSIG, so they die with the launcher even if it is killed with SIGKILL.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from protocol import Client

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    with contextlib.suppress(OSError):  # not Linux: the launcher's own clean-up still runs
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


@dataclass
class Child:
    """A server process and its address."""

    name: str
    process: subprocess.Popen[str]
    address: str


class LaunchError(RuntimeError):
    """A server did not start; the message carries what it printed."""


def start_server(name: str, argv: list[str], kind: str, timeout: float = 60.0) -> Child:
    """Start `python -m ... serve ...`, wait for its `listening on` line and a `hello`."""
    process = subprocess.Popen(
        [sys.executable, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=_die_with_parent,  # only a prctl call: safe between fork and exec
    )
    assert process.stdout is not None
    lines: list[str] = []
    found: list[str] = []
    ready = threading.Event()

    def pump() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.append(line.rstrip())
            if not found and line.startswith("listening on "):
                found.append(line.split("listening on ", 1)[1].strip())
                ready.set()
            del lines[:-200]
        ready.set()

    threading.Thread(target=pump, name=f"{name}-output", daemon=True).start()
    if not ready.wait(timeout) or not found:
        stop_process(process)
        raise LaunchError(f"{name} did not start: {' | '.join(lines[-10:]) or 'no output'}")
    address = found[0]
    deadline = time.monotonic() + timeout
    while True:
        try:
            with Client.connect(address, name="launcher", expect=kind):
                break
        except ConnectionError:
            if time.monotonic() > deadline or process.poll() is not None:
                stop_process(process)
                raise LaunchError(f"{name} at {address} does not answer hello: {' | '.join(lines[-10:])}") from None
            time.sleep(0.05)
    return Child(name, process, address)


def stop_process(process: subprocess.Popen[str], grace: float = 10.0) -> None:
    """SIGTERM, wait up to `grace` seconds, then SIGKILL."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


def start_simulator(workers: int = 1, extra: list[str] | None = None) -> Child:
    """`simulator-server serve` on a free loopback port with `workers` processes (`extra`: more flags)."""
    argv = ["-m", "simulator_server.cli", "serve", "--port", "0", "--workers", str(workers)]
    return start_server("simulator", [*argv, *(extra or [])], "simulator")


def start_predictor(model: str, models_dir: str | None = None, extra: list[str] | None = None) -> Child:
    """`prediction-server serve` of `model` on a free loopback port, with model control on (the launcher's
    commands hot-swap models); `load_model` reads from `models_dir` (default: the model's directory)."""
    if not os.path.exists(model):
        raise LaunchError(f"model file {model} does not exist")
    argv = ["-m", "prediction_server.cli", "serve", "--model", model, "--port", "0", "--model-control"]
    if models_dir:
        argv += ["--models-dir", models_dir]
    return start_server("predictor", [*argv, *(extra or [])], "predictor")


IMPORT_ENV = "ACTIVENAV_IMPORT"  # comma-separated modules both servers import (`--import`: tasks, networks)


@contextlib.contextmanager
def importing(modules: Sequence[str] | None) -> Iterator[None]:
    """For this block, the servers `Stack` starts also import `modules` (`$ACTIVENAV_IMPORT`, set and restored)."""
    before = os.environ.get(IMPORT_ENV)
    if modules:
        os.environ[IMPORT_ENV] = ",".join([*(m for m in (before or "").split(",") if m), *modules])
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(IMPORT_ENV, None)
        else:
            os.environ[IMPORT_ENV] = before


def imported() -> list[str]:
    """The modules of `$ACTIVENAV_IMPORT` (what a command's `--import` set), as both servers' `--import`s."""
    modules = [m.strip() for m in os.environ.get(IMPORT_ENV, "").split(",") if m.strip()]
    return [arg for module in modules for arg in ("--import", module)]


class Stack:
    """The two servers, started together and stopped together (a context manager); both import the modules of
    `$ACTIVENAV_IMPORT` (a command's `--import`), so that a task or network of one's own is served."""

    def __init__(self, model: str | None, *, workers: int = 1, predictor_args: list[str] | None = None,
                 simulator_args: list[str] | None = None) -> None:  # fmt: skip
        self.model = model
        self.workers = workers
        self.predictor_args = [*(predictor_args or []), *imported()]
        self.simulator_args = [*(simulator_args or []), *imported()]
        self.children: list[Child] = []

    def start(self) -> Stack:
        """Start the simulator and (with a model) the predictor."""
        try:
            self.children.append(start_simulator(self.workers, self.simulator_args))
            if self.model:
                self.children.append(start_predictor(self.model, extra=self.predictor_args))
        except BaseException:
            self.stop()
            raise
        return self

    @property
    def simulator(self) -> str:
        """The simulator's address."""
        return self.children[0].address

    @property
    def predictor(self) -> str:
        """The predictor's address."""
        if len(self.children) < 2:
            raise LaunchError("no predictor was started (no model given)")
        return self.children[1].address

    def stop(self) -> None:
        """Stop every child."""
        for child in reversed(self.children):
            stop_process(child.process)
        self.children.clear()

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_recipe(path: str, table: dict[str, Any]) -> str:
    """Write `table` (recipe fields with str, int, float or bool values) as a recipe file's `[train]` table; its
    path. JSON's scalars are TOML's."""
    with open(path, "w") as fh:
        fh.write("[train]\n" + "".join(f"{key} = {json.dumps(value)}\n" for key, value in table.items()))
    return path


def train_model(
    data: Sequence[str],
    out: str,
    *,
    init: str | None = None,
    network: str | None = None,
    epochs: int = 10,
    seed: int = 0,
    test: Sequence[str] = (),
    extra: Sequence[str] = (),
    progress: bool = False,
    code_cache: str | None = None,
    recipe: dict[str, Any] | None = None,
    imports: Sequence[str] = (),
) -> dict[str, Any]:
    """Train with `prediction-server train` as a separate process (the agent wing never imports torch).

    Returns the summary of its last stdout line (version, best_epoch, val_error, test_error); a failed run
    is a `RuntimeError` carrying the end of what it printed. With `progress`, its bar and epoch lines show
    on stderr. `recipe` (and `code_cache`, a recurrent network's encoder codes kept in that directory) are
    recipe fields (docs/recipes.md), handed over as a recipe file that lives as long as the run; `imports` are
    modules that register networks (`--import`).
    """
    argv = [sys.executable, "-m", "prediction_server.cli", "train", "--out", out, "--epochs", str(epochs),
            "--seed", str(seed)]  # fmt: skip
    for directory in data:
        argv += ["--data", directory]
    for directory in test:
        argv += ["--test", directory]
    if init:
        argv += ["--init", init]
    if network:
        argv += ["--network", network]
    for module in imports:
        argv += ["--import", module]
    table = {**(recipe or {}), **({"code_cache": code_cache} if code_cache else {})}
    argv += [*extra] if progress else [*extra, "--quiet"]
    with tempfile.TemporaryDirectory(prefix="activenav-recipe-") as tmp:
        if table:
            argv += ["--recipe", write_recipe(os.path.join(tmp, "recipe.toml"), table)]
        result = subprocess.run(argv, stdout=subprocess.PIPE, stderr=None if progress else subprocess.PIPE, text=True)
    lines = result.stdout.strip().splitlines()
    if progress:
        for line in lines[:-1]:
            print(line, file=sys.stderr, flush=True)
    if result.returncode != 0 or not lines:
        said = (result.stderr or "").strip() or "\n".join(lines)
        raise RuntimeError(f"training {out} failed (exit {result.returncode}): {said[-2000:]}")
    return json.loads(lines[-1])
