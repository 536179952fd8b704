"""Training recipes: the knobs of a training run in a TOML file (`prediction-server train --recipe FILE`).

A recipe is one `[train]` table whose keys are `TrainConfig` fields (`config.recipe_fields`), each of the
field's type; the command line's options override it. The schema and the shipped models' recipes are in
docs/recipes.md and recipes/. Importable without torch.
"""

from __future__ import annotations

import tomllib
import types
import typing
from dataclasses import MISSING, Field
from typing import Any

from prediction_server.config import NOT_IN_RECIPES, TrainConfig, recipe_fields

HINTS = typing.get_type_hints(TrainConfig)


def value_types(name: str) -> tuple[type, ...]:
    """The Python types a recipe's value of field `name` may have (TOML's: int, float, bool, str, list)."""
    hint = HINTS[name]
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) or typing.get_origin(hint) else (hint,)
    allowed = tuple(typing.get_origin(a) or a for a in args if a is not type(None))
    return (*allowed, int) if float in allowed else allowed  # TOML's 1 is a float field's 1.0


def check_recipe(table: dict[str, Any], source: str = "recipe") -> dict[str, Any]:
    """`table` checked against the schema: its fields as `TrainConfig` takes them (ints given for floats as
    floats). An unknown key, a path field, or a value of the wrong type is a `ValueError` naming it."""
    known = recipe_fields()
    checked = {}
    for key, value in table.items():
        if key in NOT_IN_RECIPES:
            raise ValueError(f"{source}: {key!r} is given on the command line (--{key}), not in a recipe")
        if key not in known:
            raise ValueError(f"{source}: no recipe field {key!r}; the fields are {', '.join(sorted(known))}")
        allowed = value_types(key)
        if (isinstance(value, bool) and bool not in allowed) or not isinstance(value, allowed):
            names = " or ".join(t.__name__ for t in allowed)
            raise ValueError(f"{source}: {key} = {value!r} should be {names}")
        checked[key] = float(value) if float in allowed and not isinstance(value, bool | str) else value
    return checked


def read_recipe(path: str) -> dict[str, Any]:
    """The recipe file at `path` (TOML, one `[train]` table), checked (`check_recipe`)."""
    try:
        with open(path, "rb") as fh:
            document = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"recipe {path} is not TOML: {exc}") from None
    extra = sorted(set(document) - {"train"})
    if extra or not isinstance(document.get("train", {}), dict):
        raise ValueError(f"recipe {path}: a recipe is one [train] table, found {extra or 'train = a value'}")
    return check_recipe(document.get("train", {}), f"recipe {path}")


def default(field: Field) -> Any:
    """A field's default value."""
    return field.default_factory() if field.default is MISSING else field.default  # type: ignore[misc]
