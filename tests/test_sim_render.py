"""The renderer: bit-exact packing, shapes, occlusion, sizes."""

from __future__ import annotations

import numpy as np
import pytest

from simulator_server.config import WorldConfig, replace_nested
from simulator_server.env import NavigationEnv
from simulator_server.raycast import Sprite, packed_to_rgb
from simulator_server.textures import pack_rgb, unpack_rgb


@pytest.mark.parametrize("shape", [(90, 120), (120, 160), (1, 1), (3, 7)])
def test_overlapping_store_conversion_is_bit_exact(shape: tuple[int, int]) -> None:
    packed = np.random.default_rng(0).integers(0, 2**24, size=shape, dtype=np.uint32)
    rgb = packed_to_rgb(packed)
    assert rgb.shape == (*shape, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, unpack_rgb(packed))
    np.testing.assert_array_equal(pack_rgb(rgb), packed)


@pytest.mark.parametrize("size", [(120, 90), (160, 120)])
def test_frames_have_the_configured_size_and_vary(size: tuple[int, int]) -> None:
    config = replace_nested(WorldConfig(), camera={"width": size[0], "height": size[1]})
    env = NavigationEnv("reach_flag", config=config)
    frame, _ = env.reset(seed=3)
    assert frame.shape == (size[1], size[0], 3) and frame.dtype == np.uint8
    assert env.observation_space.contains(frame)
    turned, *_ = env.step(2)
    assert not np.array_equal(frame, turned)
    # horizon in the middle: the ceiling is above it, the floor below, and they differ
    assert not np.array_equal(frame[0], frame[-1])


def test_a_wall_hides_what_is_behind_it() -> None:
    env = NavigationEnv("reach_flag")
    env.reset(seed=5)
    world = env.world
    x0, y0, x1, y1 = world.room.bounds
    # a sprite outside the room, straight ahead beyond the wall
    p = world.position
    direction = np.array([np.cos(world.heading), np.sin(world.heading)])
    behind = p + direction * (max(x1 - x0, y1 - y0) * 2)
    texture = world.sprite_texture("flag")
    hidden = Sprite(float(behind[0]), float(behind[1]), 5.0, 0.0, 2.5, texture)
    index, _ = world.renderer.index_image(float(p[0]), float(p[1]), world.heading, [hidden])
    levels = world.store.levels
    assert not ((index >= texture.offset) & (index < texture.offset + levels * texture.size)).any()
    # and the same sprite in front of the wall does show
    front = p + direction * 0.8
    shown = Sprite(float(front[0]), float(front[1]), 0.3, 0.0, 2.5, texture)
    index, _ = world.renderer.index_image(float(p[0]), float(p[1]), world.heading, [shown])
    assert ((index >= texture.offset) & (index < texture.offset + levels * texture.size)).any()


def test_the_flag_is_red_in_the_frame_when_the_teacher_faces_it() -> None:
    env = NavigationEnv("reach_flag")
    env.reset(seed=11)
    for _ in range(200):
        if env.teacher.known:
            break
        env.step(env.teacher_action())
    frame = env.frame.astype(int)
    red = (frame[..., 0] > 150) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    assert red.sum() > 3
