"""RemoteEnv: a simulator server as a Gymnasium environment, checked with Gymnasium's own checker."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from agent_client.remote_env import RemoteEnv
from protocol.thread import ServerThread
from simulator_server.env import NavigationEnv
from simulator_server.server import SimulatorServer


def test_check_env_passes_and_frames_match_in_process() -> None:
    with ServerThread(SimulatorServer()) as (host, port):
        made = gym.make("agent_client:ActiveNav/Remote-v0", address=f"{host}:{port}", task="reach_correct_object",
                        render_mode="rgb_array")  # fmt: skip
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(made.unwrapped, skip_render_check=False)
        made.close()
        env = RemoteEnv(f"{host}:{port}", "reach_correct_object")
        local = NavigationEnv("reach_correct_object")
        remote_frame, _ = env.reset(seed=4)
        local_frame, _ = local.reset(seed=4)
        np.testing.assert_array_equal(remote_frame, local_frame)
        for a in [0, 2, 2, 0, 3, 1]:
            np.testing.assert_array_equal(env.step(a)[0], local.step(a)[0])
        env.close()
