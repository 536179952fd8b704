"""The compiled renderer kernels against the numpy formulation they replaced, bit for bit."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from simulator_server import raycast_reference
from simulator_server.config import WorldConfig, replace_nested
from simulator_server.env import NavigationEnv
from simulator_server.tasks import TASKS
from simulator_server.textures import unpack_rgb

CAMERAS = [{}, {"width": 160, "height": 120}, {"eye_height": 0.8, "pitch_deg": -4}, {"width": 33, "height": 17}]


def assert_same_image(env: NavigationEnv, x: float, y: float, heading: float) -> None:
    world = env.world
    world.prepare()
    index, depth = world.renderer.index_image(x, y, heading, world.sprites)
    with warnings.catch_warnings():  # numpy warns on the float→int casts of rays that hit nothing
        warnings.simplefilter("ignore", RuntimeWarning)
        want_index, want_depth = raycast_reference.index_image(world.renderer, x, y, heading, world.sprites)
    np.testing.assert_array_equal(depth, want_depth, err_msg=f"depths differ at pose {(x, y, heading)}")
    np.testing.assert_array_equal(index, want_index, err_msg=f"store indices differ at pose {(x, y, heading)}")


@pytest.mark.parametrize("camera", CAMERAS, ids=["default", "160x120", "low-eye", "33x17"])
@pytest.mark.parametrize("task", sorted(TASKS))
def test_kernels_match_the_numpy_renderer_anywhere(task: str, camera: dict) -> None:
    # random poses in and around the room (outside it rays miss walls), axis-aligned headings, and poses a
    # hair from a wall: where a float32 rounding difference would show first
    env = NavigationEnv(task, config=replace_nested(WorldConfig(), camera=camera))
    rng = np.random.default_rng(7)
    for seed in range(6):
        env.reset(seed=seed)
        x0, y0, x1, y1 = env.world.room.bounds
        for k in range(25):
            pad = 3.0 if k % 4 == 0 else 0.0
            x, y = float(rng.uniform(x0 - pad, x1 + pad)), float(rng.uniform(y0 - pad, y1 + pad))
            heading = float(rng.choice([0.0, np.pi / 2, -np.pi, 7.5])) if k % 5 == 1 else float(rng.uniform(-7, 7))
            if k % 5 == 2:
                x = x0 + 1e-3
            assert_same_image(env, x, y, heading)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_kernels_match_the_numpy_renderer_along_rounds(task: str) -> None:
    # the poses an agent really takes, sprites in view and paint on the floor included; frames as RGB too
    env = NavigationEnv(task)
    env.reset(seed=11)
    rng = np.random.default_rng(3)
    seed = 11
    for step, action in enumerate(rng.choice(4, 300, p=[0.55, 0.05, 0.2, 0.2])):
        frame, _, terminated, truncated, _ = env.step(action)
        x, y = env.world.position
        assert_same_image(env, float(x), float(y), env.world.heading)
        if step % 50 == 0:
            index, _ = raycast_reference.index_image(env.world.renderer, float(x), float(y), env.world.heading,
                                                     env.world.sprites)  # fmt: skip
            np.testing.assert_array_equal(frame, unpack_rgb(env.world.store.data.take(index, mode="clip")))
        if terminated or truncated:
            seed += 1
            env.reset(seed=seed)


def test_render_into_a_given_array_and_refuse_a_wrong_one() -> None:
    env = NavigationEnv("reach_flag")
    frame, _ = env.reset(seed=2)
    out = np.zeros_like(frame)
    assert env.world.render(out=out) is out
    np.testing.assert_array_equal(out, frame)
    for bad in (np.zeros((90, 120, 4), np.uint8), np.zeros((90, 120, 3), np.float32), np.zeros((120, 90, 3), np.uint8),
                np.zeros((90, 240, 3), np.uint8)[:, ::2]):  # fmt: skip
        with pytest.raises(ValueError, match="C-contiguous"):
            env.world.render(out=bad)


def test_paint_laid_during_a_round_shows_in_the_next_frame() -> None:
    # the kernel reads the scene's paint map and offsets in place: a new colour and a region erased mid-round
    env = NavigationEnv("eat_disks")
    env.reset(seed=4)
    world = env.world
    x, y = (float(v) for v in world.position)
    c, s = np.cos(world.heading), np.sin(world.heading)
    before = world.render()
    near, far = (x + 0.3 * c, y + 0.3 * s), (x + 1.5 * c, y + 1.5 * s)  # the floor 0.3-1.5 m ahead
    ahead = (min(near[0], far[0]) - 0.4, min(near[1], far[1]) - 0.4, max(near[0], far[0]) + 0.4,
             max(near[1], far[1]) + 0.4)  # fmt: skip
    world.paint_floor(ahead, lambda xs, ys: np.ones(np.broadcast_shapes(xs.shape, ys.shape), bool), (200, 30, 30))
    painted = world.render()
    assert not np.array_equal(before, painted)
    assert_same_image(env, x, y, world.heading)
    world.paint_floor((x - 3, y - 3, x + 3, y + 3), lambda xs, ys: np.ones(np.broadcast_shapes(xs.shape, ys.shape),
                      bool), None)  # fmt: skip
    assert_same_image(env, x, y, world.heading)
