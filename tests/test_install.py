"""A non-editable install: the wheel into a fresh virtual environment, then a short evaluation from a directory
that is not the checkout, the shipped model found through `$ACTIVENAV_MODELS`."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


PACKAGES = ("protocol", "simulator_server", "prediction_server", "agent_client", "activenav_research")


def test_a_wheel_installs_and_evaluates_outside_the_checkout(tmp_path: Path) -> None:
    # built from a copy, so that the build's own folders never land in the checkout
    source = tmp_path / "source"
    for name in PACKAGES:
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                    str(source)], check=True, capture_output=True, timeout=120)  # fmt: skip
    (wheel,) = wheels.glob("activenav-*.whl")
    # the dependencies (torch, numpy, ...) come from this interpreter's site-packages; activenav from the wheel
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True,
                   capture_output=True, timeout=120)  # fmt: skip
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "ACTIVENAV_MODELS": str(ROOT / "models"), "PYTHONPATH": ""}
    where = subprocess.run([str(python), "-c", "import agent_client, activenav_research; print(agent_client.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True, timeout=60)  # fmt: skip
    assert str(venv) in where.stdout, where.stdout  # the installed copy, not the checkout
    done = subprocess.run([str(venv / "bin" / "agent-client"), "evaluate", "--task", "reach_flag", "--rounds", "2",
                           "--agents", "2", "--out", str(work / "rounds.jsonl")], cwd=work, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["rounds"] == 2 and 0 <= summary["success_rate"] <= 1
