"""`--import MODULE`: the modules a user names to register their own networks or tasks before a command runs.

This is explicit trust, as `python -m` is: a module is imported only because the command line names it, never
because a model file names a network. MODULE is found on `sys.path` plus the current directory.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Iterable
from typing import Any


def add_import_flag(parser: Any, registers: str = "networks") -> None:
    """`--import MODULE` (repeatable) on `parser` (or an argument group): the modules `import_modules` takes, as
    `args.imports`; `registers` says what such a module registers, in the help."""
    parser.add_argument("--import", dest="imports", action="append", default=[], metavar="MODULE",
                        help=f"import MODULE first (it may register {registers}; repeatable)")  # fmt: skip


def import_modules(names: Iterable[str]) -> list[str]:
    """Import each module named (the current directory first on the path, as `python -m` has it); the names
    imported. A module that is not found or fails to import is a `ValueError` naming it and why."""
    names = list(names)
    if names and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # a plug-in's own error, whatever it is, is the user's to read
            raise ValueError(f"--import {name}: {type(exc).__name__}: {exc}") from exc
    return names


def register_class(registry: dict[str, Any], cls: type, kind: str, *needed: str) -> None:
    """List plug-in class `cls` in `registry` under its `name`: the class attributes `needed` (its `name` first)
    must be set; the same class again is a no-op; another class under a taken name is a `ValueError`."""
    missing = [a for a in needed if not getattr(cls, a, None)]
    if missing:
        raise ValueError(f"{cls.__name__} needs the class attributes {', '.join(f'`{a}`' for a in needed)}")
    name = cls.name  # type: ignore[attr-defined]
    known = registry.get(name)
    if known is not None and known is not cls:
        raise ValueError(f"{kind} name {name!r} is taken by {known.__module__}.{known.__qualname__}")
    registry[name] = cls
