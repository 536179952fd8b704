"""`RemoteVecEnv`: K environments of one simulator session as a Gymnasium `VectorEnv`, stepped with one
message (`step_many`) a step; auto-resets add one `reset_many`.

It returns what `gymnasium.make_vec(id, num_envs=K, vectorization_mode="sync", label=..., teacher=...)`
of the in-process environments returns for the same seeds and actions (a test compares them): the same
batched spaces, next-step auto-reset (an environment that ended is reset by the following `step`, which
ignores its action; the reset continues that environment's own generator, as Gymnasium's does), and infos
as Gymnasium's dict of arrays with `_key` masks, `teacher_action` as an integer.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from agent_client.links import SimVecLink
from agent_client.remote_env import check_task_and_teacher, reset_options
from protocol.vector import merge_infos, vector_seeds


class RemoteVecEnv(VectorEnv):
    """`num_envs` environments of `task` on the simulator at `address`."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012 - gymnasium's API

    def __init__(self, address: str, task: str = "reach_flag", num_envs: int = 16, *, teacher: str = "memory",
                 label: bool = False) -> None:  # fmt: skip
        self.link = SimVecLink(address, name="remote-vec-env")
        check_task_and_teacher(self.link, task, teacher)
        self.task, self.teacher, self.label = task, teacher, bool(label)
        self.num_envs = num_envs
        self.single_observation_space = gym.spaces.Box(0, 255, self.link.frame_shape, np.uint8)
        self.single_action_space = gym.spaces.Discrete(len(self.link.actions))
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._options: dict[str, Any] = {}

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every environment: `seed` an int (env i gets seed + i), a list, or None."""
        seeds = vector_seeds(seed, self.num_envs)
        self._options = reset_options(self.link, options, self.teacher, self.label)
        frames, infos = self.link.reset_many(self.task, seeds, **self._options)
        self._autoreset[:] = False
        return frames.copy(), merge_infos([self._local(info) for info in infos], self.num_envs)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One action per environment; environments that ended on the last step are reset instead."""
        actions = np.asarray(actions).reshape(self.num_envs)
        names: list[str | None] = [None if self._autoreset[i] else self.link.actions[int(a)]
                                   for i, a in enumerate(actions)]  # fmt: skip
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        step_infos: list[dict[str, Any] | None] = [None] * self.num_envs
        # the observations: a new writable array each step (the frames decoded from a reply are read-only)
        observations = np.empty((self.num_envs, *self.link.frame_shape), dtype=np.uint8)
        if any(name is not None for name in names):
            frames, r, term, trunc, step_infos = self.link.step_many(names)
            observations[...] = frames  # every environment's frame, those that did not step included
            for i, name in enumerate(names):
                if name is not None:
                    rewards[i], terminated[i], truncated[i] = r[i], term[i], trunc[i]
        reset = np.nonzero(self._autoreset)[0].tolist()
        if reset:
            frames, reset_infos = self.link.reset_many(self.task, [None] * len(reset), indices=reset, **self._options)
            for j, i in enumerate(reset):
                observations[i] = frames[j]
                step_infos[i] = reset_infos[j]
        infos = [self._local(info) for info in step_infos if info is not None]
        assert len(infos) == self.num_envs
        self._autoreset = terminated | truncated
        return observations, rewards, terminated, truncated, merge_infos(infos, self.num_envs)

    def _local(self, info: dict[str, Any]) -> dict[str, Any]:
        if "teacher_action" in info:
            info["teacher_action"] = self.link.actions.index(info["teacher_action"])
        return info

    def close_extras(self, **kwargs: Any) -> None:
        """Close the session."""
        self.link.close()
