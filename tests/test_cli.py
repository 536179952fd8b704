"""The one CLI convention of the three commands: a JSON object as the last stdout line (and in `--json FILE`),
a user error as one line on stderr with exit code 1, help on every flag."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from activenav_research.cli import build_parser as research_parser
from agent_client.cli import build_parser as agent_parser
from prediction_server.cli import build_parser as predictor_parser
from simulator_server.cli import build_parser as simulator_parser

PARSERS = {"agent-client": agent_parser, "simulator-server": simulator_parser, "prediction-server": predictor_parser,
           "activenav-research": research_parser}  # fmt: skip
MODULES = {"agent-client": "agent_client.cli", "simulator-server": "simulator_server.cli",
           "prediction-server": "prediction_server.cli", "activenav-research": "activenav_research.cli"}  # fmt: skip


def run(prog: str, *argv: str, timeout: float = 50) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", MODULES[prog], *argv], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_every_flag_has_help_and_every_summary_command_takes_json(prog: str) -> None:
    (sub,) = (a for a in PARSERS[prog]()._actions if isinstance(a, argparse._SubParsersAction))
    for command, parser in sub.choices.items():
        flags = {s for a in parser._actions for s in a.option_strings}
        missing = [a.option_strings for a in parser._actions if a.option_strings and a.help is None]
        assert not missing, f"{prog} {command}: flags without help {missing}"
        if command not in ("serve", "up"):  # servers run until stopped; every other command ends in a summary
            assert "--json" in flags, f"{prog} {command} has no --json FILE"


CUDA = torch.cuda.is_available()


@pytest.mark.parametrize(
    ("prog", "argv", "says"),
    [
        ("prediction-server", ["train", "--data", "/nonexistent", "--out", "/tmp/never.safetensors"], "no manifest"),
        ("simulator-server", ["time-limits", "--tasks", "fly", "--rounds", "1"], "unknown task"),
        ("simulator-server", ["frames", "--width", "8"], "at least 16x16"),
        ("simulator-server", ["serve", "--workers", "2", "--time-limit", "fly=30"], "unknown task 'fly'"),
        ("simulator-server", ["serve", "--time-limit", "reach_flag=0"], "at least 1 frame"),
        ("simulator-server", ["serve", "--time-limit", "reach_flag"], "TASK=FRAMES"),
        ("activenav-research", ["teacher-ablations", "--variants", "slip:2", "--rounds", "1"], "teacher flaw 'slip:2'"),
        (
            "agent-client",
            ["collect", "--task", "reach_flag", "--frames", "1", "--out", "/tmp/x", "--sim", "127.0.0.1:1"],
            "127.0.0.1:1",
        ),
        ("prediction-server", ["init", "--network", "nope", "--out", "/tmp/never.safetensors"], "unknown network"),
        pytest.param(
            "prediction-server",
            ["serve", "--model", "models/reach_flag.safetensors", "--device", "cuda"],
            "no CUDA device",
            marks=pytest.mark.skipif(CUDA, reason="a CUDA device is present"),
        ),
    ],
)
def test_a_user_error_is_one_line_and_exit_code_1(prog: str, argv: list[str], says: str) -> None:
    done = run(prog, *argv)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"{prog} {argv[0]}: ") and says in lines[0]


def test_the_summary_is_the_last_stdout_line_and_the_json_file(tmp_path: Path) -> None:
    out = tmp_path / "summary.json"
    done = run("prediction-server", "init", "--network", "small_cnn", "--out", str(tmp_path / "m.safetensors"),
               "--json", str(out))  # fmt: skip
    assert done.returncode == 0, done.stderr
    last = json.loads(done.stdout.strip().splitlines()[-1])
    assert last == json.loads(out.read_text()) and last["network"] == "small_cnn" and len(last["version"]) == 12


CONNECTION = {"--sim", "--predictor", "--timeout", "--import"}  # shared by the agent commands; not counted


def options(prog: str, command: str) -> list[str]:
    """The options `PROG COMMAND --help` lists, counted as the house rule says: less -h, --json, --version and
    the shared connection options."""
    (sub,) = (a for a in PARSERS[prog]()._actions if isinstance(a, argparse._SubParsersAction))
    listed = [a for a in sub.choices[command]._actions if a.option_strings and a.help != argparse.SUPPRESS]
    return [a.option_strings[-1] for a in listed if not {"-h", "--json", "--version"} & set(a.option_strings)
            and not CONNECTION & set(a.option_strings)]  # fmt: skip


def test_the_main_commands_fit_on_a_screen() -> None:
    assert len(options("prediction-server", "train")) <= 15, options("prediction-server", "train")
    assert len(options("agent-client", "evaluate")) <= 12, options("agent-client", "evaluate")
    (sub,) = (a for a in simulator_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"serve", "bench", "frames", "time-limits"}


@pytest.mark.parametrize("prog", sorted(PARSERS))
def test_every_cli_has_a_version_and_shows_every_default(prog: str) -> None:
    done = run(prog, "--version")
    assert done.returncode == 0 and done.stdout.startswith(f"{prog} "), done.stderr
    (sub,) = (a for a in PARSERS[prog]()._actions if isinstance(a, argparse._SubParsersAction))
    for command, parser in sub.choices.items():
        text = parser.format_help()
        for a in parser._actions:
            if a.option_strings and a.help != argparse.SUPPRESS and a.default not in (None, False, argparse.SUPPRESS):
                assert "default" in (parser._get_formatter()._expand_help(a)), f"{prog} {command} {a.option_strings}"
        assert "default" in text or command in ("serve",), f"{prog} {command}"


@pytest.mark.parametrize(
    ("prog", "argv", "new"),
    [
        ("agent-client", ["reproduce", "--help"], "activenav-research reproduce"),
        ("simulator-server", ["teacher-ablations", "--help"], "activenav-research teacher-ablations"),
        ("simulator-server", ["visibility", "--help"], "activenav-research visibility"),
        ("simulator-server", ["fairness", "--help"], "simulator-server bench --fairness"),
        ("agent-client", ["evaluate", "--task", "reach_flag", "--shadow", "--help"], "activenav-research evaluate"),
    ],
)
def test_a_moved_command_still_runs_and_names_its_new_form(prog: str, argv: list[str], new: str) -> None:
    done = run(prog, *argv)
    assert done.returncode == 0, done.stderr
    assert f"use: {new}" in done.stderr and "deprecated" in done.stderr
    assert f"usage: {new.split(' --')[0]}" in " ".join(done.stdout.split())
