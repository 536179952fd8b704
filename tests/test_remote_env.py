"""RemoteEnv: a simulator server as a Gymnasium environment, checked with Gymnasium's own checker."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from agent_client.remote_env import RemoteEnv
from protocol.errors import EpisodeOver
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


def run_script(env: gym.Env) -> list:
    """A seeded script of everything a user does with an env; every return value, in order."""
    out: list = []
    out.append(env.reset(seed=8, options={"teacher": "visual", "label": True}))
    rng = np.random.default_rng(8)
    for i in range(60):
        action = env.unwrapped.teacher_action() if i % 3 else int(rng.integers(4))
        out.append(env.step(action))
    out.append(env.reset(seed=10, options={"label": True, "goal": True}))  # infos with `teacher_goal`
    for _ in range(40):
        out.append(env.step(env.unwrapped.teacher_action()))
    assert any("teacher_goal" in step[4] for step in out[-40:])
    out.append(env.reset(seed=9, options={"time_limit": 3}))
    for _ in range(3):
        out.append(env.step(2))
    with pytest.raises(EpisodeOver):
        env.step(0)
    with pytest.raises(EpisodeOver):
        env.unwrapped.teacher_action()
    for options in ({"colour": "blue"}, {"teacher": "psychic"}, {"time_limit": 0}):
        with pytest.raises(ValueError) as caught:
            env.reset(seed=1, options=options)
        out.append(str(caught.value))
    return out


def assert_same(a: object, b: object) -> None:
    if isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, dict):
        assert sorted(a) == sorted(b)
        for k in a:
            assert_same(a[k], b[k])
    else:
        assert type(a) is type(b) and a == b, (a, b)


def test_remote_env_returns_exactly_what_the_local_env_returns() -> None:
    with ServerThread(SimulatorServer()) as (host, port):
        remote = RemoteEnv(f"{host}:{port}", "reach_flag", label=True)
        local = NavigationEnv("reach_flag", label=True)
        try:
            assert_same(run_script(remote), run_script(local))
            assert remote.observation_space == local.observation_space
            assert remote.action_space == local.action_space
        finally:
            remote.close()


@pytest.mark.parametrize("sessions", ["one", "two servers", "one server twice"])
def test_remote_vector_env_returns_what_the_local_sync_vector_env_returns(sessions: str) -> None:
    """One session, or the vector spread over two servers (or two sessions of one): the same as in process."""
    from agent_client.remote_vec_env import RemoteVecEnv

    with ServerThread(SimulatorServer()) as (host, port), ServerThread(SimulatorServer()) as (host2, port2):
        addresses = {"one": f"{host}:{port}", "two servers": [f"{host}:{port}", f"{host2}:{port2}"],
                     "one server twice": [f"{host}:{port}"] * 2}[sessions]  # fmt: skip
        remote = RemoteVecEnv(addresses, "follow_line", num_envs=3, label=True)
        local = gym.make_vec("simulator_server:ActiveNav/FollowLine-v1", num_envs=3, vectorization_mode="sync",
                             label=True)  # fmt: skip
        try:
            assert remote.observation_space == local.observation_space and remote.action_space == local.action_space
            assert_same(remote.reset(seed=[4, 5, 6]), local.reset(seed=[4, 5, 6]))
            rng = np.random.default_rng(0)
            resets = 0
            for _ in range(150):  # forward and left turns leave the band: auto-resets on the generators' seeds
                actions = rng.choice(4, 3, p=[0.6, 0.0, 0.4, 0.0])
                got, want = remote.step(actions), local.step(actions)
                assert_same(got, want)
                resets += int((got[2] | got[3]).sum())
            assert resets >= 3
        finally:
            remote.close()
            local.close()


def test_a_remote_vector_needs_an_address_and_an_environment_per_session() -> None:
    from agent_client.remote_vec_env import RemoteVecEnv

    with pytest.raises(ValueError, match="at least one simulator address"):
        RemoteVecEnv([], "reach_flag", num_envs=2)
    with pytest.raises(ValueError, match="cannot fill 3 sessions"):
        RemoteVecEnv(["127.0.0.1:1"] * 3, "reach_flag", num_envs=2)
