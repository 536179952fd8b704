"""`RemoteVecEnv`: K environments in one or more simulator sessions as a Gymnasium `VectorEnv`, stepped with
one message (`step_many`) per session a step; auto-resets add one `reset_many` per session that has any.

It returns what `gymnasium.make_vec(id, num_envs=K, vectorization_mode="sync", label=..., teacher=...)`
of the in-process environments returns for the same seeds and actions (a test compares them): the same
batched spaces, next-step auto-reset (an environment that ended is reset by the following `step`, which
ignores its action; the reset continues that environment's own generator, as Gymnasium's does), and infos
as Gymnasium's dict of arrays with `_key` masks, `teacher_action` as an integer.

Given several addresses, the K environments are spread over one session on each, as evenly as they go, in
order (environments 0..k1-1 on the first, and so on; an address listed twice holds two sessions). A step
sends every session its message before it waits for any reply, so the simulators step their shares at the
same time: several simulator processes or hosts behind one vector.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from agent_client.links import SimVecLink
from agent_client.lockstep import spread
from agent_client.remote_env import check_task_and_teacher, reset_options
from protocol.vector import merge_infos, vector_seeds


class RemoteVecEnv(VectorEnv):
    """`num_envs` environments of `task` on the simulator at `address`, or spread over several addresses."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012 - gymnasium's API

    def __init__(self, address: str | Sequence[str], task: str = "reach_flag", num_envs: int = 16, *,
                 teacher: str = "memory", label: bool = False) -> None:  # fmt: skip
        addresses = [address] if isinstance(address, str) else list(address)
        if not addresses:
            raise ValueError("RemoteVecEnv needs at least one simulator address")
        if num_envs < len(addresses):
            raise ValueError(f"{num_envs} environments cannot fill {len(addresses)} sessions; pass fewer addresses")
        self.links: list[SimVecLink] = []
        try:
            for a in addresses:
                self.links.append(SimVecLink(a, name="remote-vec-env"))
            first = self.links[0]
            for link in self.links:
                check_task_and_teacher(link, task, teacher)
                if (link.actions, link.frame_shape, link.world) != (first.actions, first.frame_shape, first.world):
                    raise ValueError(f"the simulators at {first.address} and {link.address} serve different worlds, "
                                     "frames or actions: one vector needs the same world in every session")  # fmt: skip
        except BaseException:
            self.close_extras()
            raise
        self.link = self.links[0]  # the first session: actions, frame shape
        self.task, self.teacher, self.label = task, teacher, bool(label)
        self.num_envs = num_envs
        counts = spread(num_envs, len(self.links))
        self._shares = [range(sum(counts[:i]), sum(counts[: i + 1])) for i in range(len(counts))]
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
        pending = [link.send_reset_many(self.task, [seeds[i] for i in share], **self._options)
                   for link, share in zip(self.links, self._shares, strict=True)]  # fmt: skip
        observations = np.empty((self.num_envs, *self.link.frame_shape), dtype=np.uint8)
        infos: list[dict[str, Any]] = []
        for link, share, p in zip(self.links, self._shares, pending, strict=True):
            frames, share_infos = link.reset_many_reply(p)
            observations[share.start : share.stop] = frames
            infos += share_infos
        self._autoreset[:] = False
        return observations, merge_infos([self._local(info) for info in infos], self.num_envs)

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
        # every session that has an environment to step gets its message before any reply is read
        stepping = [(link, share, link.send_step_many(names[share.start : share.stop]))
                    for link, share in zip(self.links, self._shares, strict=True)
                    if any(names[i] is not None for i in share)]  # fmt: skip
        for link, share, pending in stepping:
            frames, r, term, trunc, infos = link.step_many_reply(pending)
            observations[share.start : share.stop] = frames  # every frame, those that did not step included
            for j, i in enumerate(share):
                if names[i] is not None:
                    rewards[i], terminated[i], truncated[i], step_infos[i] = r[j], term[j], trunc[j], infos[j]
        resetting = []
        for link, share in zip(self.links, self._shares, strict=True):
            reset = [i for i in share if self._autoreset[i]]
            if reset:
                indices = [i - share.start for i in reset]
                resetting.append((link, reset, link.send_reset_many(self.task, [None] * len(reset), indices=indices,
                                                                    **self._options)))  # fmt: skip
        for link, reset, pending in resetting:
            frames, reset_infos = link.reset_many_reply(pending)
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
        """Close the sessions."""
        for link in self.links:
            link.close()
