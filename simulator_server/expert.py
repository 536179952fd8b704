"""The teacher as a policy of vector environments, for imitation-learning libraries.

`TeacherPolicy(venv)` is a callable `(observations, states, episode_starts) -> (actions, states)`, the
shape that the `imitation` library's rollout collection (`imitation.data.rollout.generate_trajectories`)
and Stable-Baselines3's `predict` convention use, so behaviour cloning or DAgger from our teacher needs no
glue. It asks each sub-environment for `expert_action()` (the teacher's action; 0 for one whose round is
over and whose next step is an auto-reset): through `env_method` on a Stable-Baselines3
`VecEnv` (`DummyVecEnv`, `SubprocVecEnv`), through `call` on a Gymnasium `VectorEnv`. Neither library is
imported here.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class TeacherPolicy:
    """The teacher's actions for every sub-environment of `venv`, in order."""

    def __init__(self, venv: Any) -> None:
        if not (hasattr(venv, "env_method") or hasattr(venv, "call")):
            raise TypeError(f"{type(venv).__name__} is neither a Stable-Baselines3 VecEnv nor a Gymnasium VectorEnv")
        self.venv = venv

    def __call__(self, observations: Any, states: Any = None, episode_starts: Any = None) -> tuple[np.ndarray, None]:
        """The teacher's action ids for the current state of each sub-environment (observations unused)."""
        if hasattr(self.venv, "env_method"):
            actions = self.venv.env_method("expert_action")
        else:
            actions = self.venv.call("expert_action")
        return np.asarray(actions, dtype=np.int64), None
