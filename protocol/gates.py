"""The backend gates' file: what `agent-client gate` writes and `prediction-server serve --backend auto` reads.

`MODELS_DIR/gates/NAME.json` (NAME: the model file's stem) maps a model version, then a CPU key (the
predictor's `model_info` `cpu`), to an entry:

    {"measured": "2026-12-24", "task": ..., "frames": 5062, "rounds": 1000, "reference": "torch:fp32",
     "reference_success": 1.0, "choice": "torch:bf16",
     "backends": {"BACKEND:PRECISION": {"frames_per_s", "agreement", "success", "won", "lost", "mcnemar_p",
                                        "passed"} | {"error", "passed": false}, ...}}

`choose` is the one rule both sides apply to an entry.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from protocol.atomicfile import atomic_write

MARGIN = 0.10
"""A backend other than torch is chosen only where it served at least this much faster than torch's fastest
row: a few per cent is within the noise of one machine's speed from one minute to the next, and not worth
another runtime (or `compile`'s seconds of compiling at every start)."""


def gate_path(models_dir: str | os.PathLike[str], name: str) -> Path:
    """Where the gate results of model `name` (its file's stem) are kept."""
    return Path(models_dir) / "gates" / f"{name}.json"


def read_entry(models_dir: str | os.PathLike[str], name: str, version: str, cpu: str) -> dict[str, Any] | None:
    """The entry for model `name` at `version` on `cpu`, or None (no file, no entry, or not JSON)."""
    try:
        gates = json.loads(gate_path(models_dir, name).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    entry = gates.get(version, {}).get(cpu) if isinstance(gates, dict) else None
    return entry if isinstance(entry, dict) else None


def write_entry(models_dir: str | os.PathLike[str], name: str, version: str, cpu: str, entry: dict[str, Any]) -> Path:
    """Add (or replace) the entry for `version` on `cpu`, keeping the file's others; its path."""
    path = gate_path(models_dir, name)
    try:
        gates = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        gates = {}
    gates.setdefault(version, {})[cpu] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, (json.dumps(gates, indent=1, sort_keys=True) + "\n").encode())
    return path


def choose(entry: dict[str, Any] | None, exclude: tuple[str, ...] = ()) -> tuple[str, str | None]:
    """(backend, precision) to serve from an entry: among the rows that passed (leaving out the backends in
    `exclude`), torch's fastest, unless another served at least `MARGIN` faster; ("torch", None: the asked
    precision) without an entry or where none passed."""
    rows = (entry or {}).get("backends", {})
    passed = {k: r["frames_per_s"] for k, r in rows.items() if r.get("passed") and k.split(":")[0] not in exclude}
    if not passed:
        return "torch", None
    torch_rows = {k: v for k, v in passed.items() if k.startswith("torch:")}
    best = max(passed, key=passed.__getitem__)
    if torch_rows:
        ours = max(torch_rows, key=torch_rows.__getitem__)
        if passed[best] < (1 + MARGIN) * torch_rows[ours]:
            best = ours
    backend, _, precision = best.partition(":")
    return backend, precision or None
