"""The seeds of a vector of environments, one convention on both sides of the wire: the native
`NavigationVectorEnv` and the remote `RemoteVecEnv` (whose `reset_many` takes the list as it is)."""

from __future__ import annotations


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
