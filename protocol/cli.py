"""The one command-line convention of `simulator-server`, `prediction-server`, `agent-client` and the benches.

- A command prints its human summary, and as its last stdout line one JSON object (`emit`); `--json FILE`
  (`add_json_flag`) also writes that object to FILE, atomically.
- A user error (a bad argument, a missing file, an unknown task, a server that is not there) is one line on
  stderr, `PROG COMMAND: what went wrong`, and exit code 1 (`run_command`); Ctrl-C is exit code 130.
  Library code raises exceptions (`ValueError`, `OSError`, the data-set and model-file errors) and never
  `SystemExit`; only this wrapper turns them into an exit code.
- Every parser is a `Parser`: `--version`, and the default of every option shown in `--help`.
- A command that moved keeps working for one release: `forward_moved` runs its new form and says so.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from collections.abc import Callable
from typing import Any

from protocol.atomicfile import atomic_write
from protocol.errors import ProtocolError

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, ProtocolError, RuntimeError, KeyError)


PROGRAMS = {"simulator_server": "simulator-server", "prediction_server": "prediction-server",
            "agent_client": "agent-client", "activenav_research": "activenav-research"}  # fmt: skip


def version() -> str:
    """The installed distribution's version (`activenav`), or the source tree's when it is not installed."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("activenav")
    except PackageNotFoundError:
        return "0+unknown"


class DefaultsFormatter(argparse.HelpFormatter):
    """Shows each option's default after its help, unless the help already names it (or there is none)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        shown = "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings
        return text if shown else f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An `ArgumentParser` with the one convention: `DefaultsFormatter`; its subcommands are `Parser`s too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsFormatter)
        super().__init__(*args, **kwargs)


def program_parser(prog: str, description: str) -> Parser:
    """The top-level parser of a console script, with `--version`."""
    parser = Parser(prog=prog, description=description)
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    return parser


def forward_moved(prog: str, argv: list[str], moved: dict[str, tuple[str, ...]]) -> int | None:
    """If `argv` starts with a command that moved (`moved`: old name → the new command line's head, e.g.
    `("activenav-research", "teacher-ablations")`), say its new name on stderr and run the new form with the
    rest of `argv` in a child process (never an import: the new home may be a package this one must not
    import); its exit code. None when the command did not move."""
    if not argv or argv[0] not in moved:
        return None
    new = moved[argv[0]]
    print(f"{prog} {argv[0]} is deprecated and will be removed in the next release; use: {' '.join(new)}",
          file=sys.stderr, flush=True)  # fmt: skip
    module = {v: k for k, v in PROGRAMS.items()}[new[0]]
    return subprocess.call([sys.executable, "-m", f"{module}.cli", *new[1:], *argv[1:]])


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
