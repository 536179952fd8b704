"""`NavigationVectorEnv`: N worlds of one task as one Gymnasium `VectorEnv`, their frames rendered in one
batch (`batch.render_batch`: one cast and one gather for all N).

`gymnasium.make_vec("simulator_server:ActiveNav/ReachFlag-v1", num_envs=N,
vectorization_mode="vector_entry_point", label=True)` makes one. It returns exactly what the `sync` mode
(N separate environments) returns for the same seeds and actions — observations, rewards, terminations,
truncations and infos (a test compares them) — with the same next-step auto-reset: an environment that ended
is reset by the following `step`, which ignores its action, from its own generator; `label` and `teacher`
hold for every reset, so every observation an agent can act on comes with its `teacher_action`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from protocol.vector import merge_infos, vector_seeds
from simulator_server.batch import render_batch
from simulator_server.config import WorldConfig
from simulator_server.env import NavigationEnv


class NavigationVectorEnv(VectorEnv):
    """`num_envs` environments of `task`, stepped together and rendered as one batch."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": ["rgb_array"]}  # noqa: RUF012

    def __init__(self, task: str = "reach_flag", num_envs: int = 16, *, teacher: str = "memory",
                 label: bool = False, config: WorldConfig | None = None,
                 render_mode: str | None = None) -> None:  # fmt: skip
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")
        # each environment skips its own rendering; the batch renders all frames at once
        self.envs = [NavigationEnv(task, teacher=teacher, label=label, config=config, render=False)
                     for _ in range(num_envs)]  # fmt: skip
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._frames = np.zeros((num_envs, *self.single_observation_space.shape), dtype=np.uint8)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment: `seed` an int (env i gets seed + i), a list of seeds, or None."""
        seeds = vector_seeds(seed, self.num_envs)
        infos = [env.reset(seed=s, options=options)[1] for env, s in zip(self.envs, seeds, strict=True)]
        self._autoreset[:] = False
        return self._render(), merge_infos(infos, self.num_envs)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One action per environment; environments that ended on the last step are reset instead."""
        actions = np.asarray(actions).reshape(self.num_envs)
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        infos = []
        for i, env in enumerate(self.envs):
            if self._autoreset[i]:
                _, info = env.reset()
            else:
                _, rewards[i], terminated[i], truncated[i], info = env.step(actions[i])
            infos.append(info)
        self._autoreset = terminated | truncated
        return self._render(), rewards, terminated, truncated, merge_infos(infos, self.num_envs)

    def _render(self) -> np.ndarray:
        frames = render_batch([env.world for env in self.envs])
        for env, frame in zip(self.envs, frames, strict=True):
            env.frame = frame  # what each environment's own render() and step() then return
        self._frames = frames
        return frames.copy()

    def render(self) -> tuple[np.ndarray, ...] | None:
        """The frames (`rgb_array`), one per environment."""
        return tuple(self._frames) if self.render_mode == "rgb_array" else None

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call method (or read attribute) `name` of every environment, e.g. `call("teacher_action")`."""
        results = []
        for env in self.envs:
            attr = getattr(env, name)
            results.append(attr(*args, **kwargs) if callable(attr) else attr)
        return tuple(results)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute `name` of every environment."""
        return tuple(getattr(env, name) for env in self.envs)
