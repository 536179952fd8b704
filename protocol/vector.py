"""The seeds and the infos of a vector of environments, one convention on both sides of the wire: the native
`NavigationVectorEnv` and the remote `RemoteVecEnv` (whose `reset_many` takes the list as it is)."""

from __future__ import annotations

from typing import Any

import numpy as np


def vector_seeds(seed: int | list[int | None] | None, num_envs: int) -> list[int | None]:
    """Gymnasium's reset seeds for `num_envs` environments: None for each (every environment continues its own
    generator), an int (environment i gets seed + i), or a list of one seed (or None) per environment; a list
    of another length is a `ValueError`."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, int):
        return [seed + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"seed has {len(seeds)} entries for {num_envs} environments")
    return seeds


def merge_infos(infos: list[dict[str, Any]], num_envs: int) -> dict[str, Any]:
    """The vector info of per-environment `infos` (entry i is environment i's), exactly as Gymnasium's
    `VectorEnv._add_info` builds it one environment at a time: an array per key, typed by the first value
    (numbers and bools by their type, arrays stacked, anything else an object array), a boolean mask `_key`
    of the environments that have it, dictionaries merged recursively. One array and one assignment per key
    instead of one per key and environment: several times faster at 16 environments."""
    keys = infos[0].keys() if infos else {}.keys()
    if len(infos) == num_envs and all(info.keys() == keys for info in infos):  # the usual case: one set of keys
        every = list(range(num_envs))
        where: dict[str, list[int]] = {key: every for key in keys}
    else:
        where = {}
        for i, info in enumerate(infos):
            for key in info:
                where.setdefault(key, []).append(i)
    merged: dict[str, Any] = {}
    for key, envs in where.items():
        rows: Any = slice(None) if len(envs) == num_envs else envs  # a slice assigns faster than an index list
        values = [infos[i][key] for i in envs]
        first = values[0]
        if key != "final_obs" and isinstance(first, dict):
            having = set(envs)
            array: Any = merge_infos([infos[i][key] if i in having else {} for i in range(len(infos))], num_envs)
        elif key != "final_obs" and (type(first) in (int, float, bool) or issubclass(type(first), np.number)):
            array = np.zeros(num_envs, dtype=type(first))
            array[rows] = values
        elif key != "final_obs" and isinstance(first, np.ndarray):
            array = np.zeros((num_envs, *first.shape), dtype=first.dtype)
            array[rows] = values
        else:
            array = np.full(num_envs, fill_value=None, dtype=object)
            for i, value in zip(envs, values, strict=True):  # one by one: a list value is one object, not a row
                array[i] = value
        mask = np.zeros(num_envs, dtype=np.bool_)
        mask[rows] = True
        merged[key], merged[f"_{key}"] = array, mask
    return merged
