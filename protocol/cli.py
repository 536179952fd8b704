"""The one command-line convention of `simulator-server`, `prediction-server`, `agent-client` and the benches.

- A command prints its human summary, and as its last stdout line one JSON object (`emit`); `--json FILE`
  (`add_json_flag`) also writes that object to FILE, atomically.
- A user error (a bad argument, a missing file, an unknown task, a server that is not there) is one line on
  stderr, `PROG COMMAND: what went wrong`, and exit code 1 (`run_command`); Ctrl-C is exit code 130.
  Library code raises exceptions (`ValueError`, `OSError`, the data-set and model-file errors) and never
  `SystemExit`; only this wrapper turns them into an exit code.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
from collections.abc import Callable
from typing import Any

from protocol.atomicfile import atomic_write
from protocol.errors import ProtocolError

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, ProtocolError, RuntimeError, KeyError)


PROGRAMS = {"simulator_server": "simulator-server", "prediction_server": "prediction-server",
            "agent_client": "agent-client"}  # fmt: skip


def command_line(argv: list[str] | None = None) -> str:
    """The running command (`sys.argv`) as a person would type it: a package's `cli.py` (`python -m
    agent_client.cli ...`) is named by its console script (`agent-client ...`); arguments shell-quoted."""
    argv = list(sys.argv if argv is None else argv)
    head = argv[0] if argv else ""
    parent = os.path.basename(os.path.dirname(head))
    if os.path.basename(head) == "cli.py" and parent in PROGRAMS:
        argv[0] = PROGRAMS[parent]
    elif os.path.basename(head) in PROGRAMS.values():
        argv[0] = os.path.basename(head)
    return " ".join(shlex.quote(a) for a in argv)


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    """`--json FILE`: also write the command's summary (its last stdout line) to FILE."""
    parser.add_argument("--json", metavar="FILE", help="also write the summary (the last stdout line) to FILE as JSON")


def emit(summary: Any, json_file: str | None = None) -> None:
    """Print `summary` as the last stdout line (one JSON object); with `json_file`, also write it there."""
    text = json.dumps(summary)
    print(text, flush=True)
    if json_file:
        atomic_write(json_file, (json.dumps(summary, indent=1) + "\n").encode())


def run_command(prog: str, command: str | None, body: Callable[[], int],
                errors: tuple[type[BaseException], ...] = ()) -> int:  # fmt: skip
    """Run one command's `body`; a user error becomes one line on stderr and exit code 1."""
    try:
        return body()
    except (*USER_ERRORS, *errors) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"{prog}{' ' + command if command else ''}: {message}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}{' ' + command if command else ''}: interrupted", file=sys.stderr, flush=True)
        return 130
