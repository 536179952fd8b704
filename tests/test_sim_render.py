"""The renderer: bit-exact packing, shapes, occlusion, sizes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simulator_server.config import CameraConfig, WorldConfig, replace_nested
from simulator_server.env import NavigationEnv
from simulator_server.kernels import gather_rgb
from simulator_server.raycast import Sprite
from simulator_server.rooms import room_from_polygon
from simulator_server.textures import pack_rgb, unpack_rgb
from simulator_server.world import World


@pytest.mark.parametrize("shape", [(90, 120), (120, 160), (1, 1), (3, 7)])
def test_the_gather_of_packed_texels_is_bit_exact(shape: tuple[int, int]) -> None:
    packed = np.random.default_rng(0).integers(0, 2**24, size=shape, dtype=np.uint32)
    rgb = np.empty((*shape, 3), dtype=np.uint8)
    gather_rgb(packed.reshape(-1), np.arange(packed.size, dtype=np.int32).reshape(shape), rgb)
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
    # the ceiling above the horizon and the floor below it differ
    assert not np.array_equal(frame[0], frame[-1])


@pytest.mark.parametrize("camera", [{}, {"eye_height": 1.25, "pitch_deg": 0.0}, {"eye_height": 0.8, "pitch_deg": -4}])
def test_a_wall_hides_what_is_behind_it(camera: dict) -> None:
    env = NavigationEnv("reach_flag", config=replace_nested(WorldConfig(), camera=camera))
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


# --- the camera of the world's second version: eye height and pitch --------------------------------------


def empty_world(camera: dict | None = None, side: float = 20.0) -> World:
    """A square room with the agent at (1, side/2) facing +x, nothing painted yet."""
    config = replace_nested(WorldConfig(), camera=camera or {})
    world = World(config)
    world.build(np.random.default_rng(0), room_from_polygon(np.array([[0, 0], [side, 0], [side, side], [0, side]])))
    world.place_agent(np.array([1.0, side / 2]), 0.0)
    return world


def paint_ahead(world: World, near: float, far: float) -> None:
    """Paint the floor straight ahead of the agent from `near` to `far` metres, 2 m wide."""
    x, y = world.position
    world.paint_floor((x + near, y - 1, x + far, y + 1),
                      lambda xs, ys: (xs >= x + near) & (xs < x + far), (250, 0, 250))  # fmt: skip


def painted_rows(world: World) -> np.ndarray:
    frame = world.render().astype(int)
    magenta = (frame[..., 0] > 2 * frame[..., 1] + 10) & (frame[..., 2] > 2 * frame[..., 1] + 10)
    return np.nonzero(magenta.any(axis=1))[0]


def test_the_default_camera_shows_the_floor_from_under_a_metre() -> None:
    cam = CameraConfig()
    # the derivation in CameraConfig's docstring
    assert cam.horizon == pytest.approx(45 - cam.focal * math.tan(math.radians(6.0)))
    assert cam.nearest_floor == pytest.approx(cam.focal * 0.4 / (89.5 - cam.horizon))
    assert cam.nearest_floor <= 1.0
    above, below = cam.vertical_fov_deg
    assert above == pytest.approx(math.degrees(math.atan(cam.horizon / cam.focal)))
    assert above + below == pytest.approx(2 * math.degrees(math.atan(45 / cam.focal)), abs=0.5)
    # the first version's camera saw the floor only from 2.9 m
    assert CameraConfig(eye_height=1.25, pitch_deg=0.0).nearest_floor == pytest.approx(2.92, abs=0.01)


def test_floor_rows_follow_the_derivation() -> None:
    world = empty_world()
    cam = world.config.camera
    near = cam.nearest_floor
    paint_ahead(world, 0.0, near - 0.04)  # wholly under the frame's bottom edge
    assert len(painted_rows(world)) == 0
    paint_ahead(world, 0.0, near + 0.06)  # reaches into the bottom row
    assert painted_rows(world).max() == cam.height - 1
    world = empty_world()
    paint_ahead(world, 4.0, 30.0)  # its near edge at 4 m: row horizon + f * eye / 4
    expected = cam.horizon + cam.focal * cam.eye_height / 4.0
    assert abs(painted_rows(world).max() + 0.5 - expected) <= 1.0


@pytest.mark.parametrize("camera", [{}, {"eye_height": 1.25, "pitch_deg": 0.0}, {"width": 160, "height": 120}])
def test_a_wall_spans_the_rows_its_height_and_depth_give(camera: dict) -> None:
    world = empty_world(camera)
    cam = world.config.camera
    world.prepare()
    index, depth = world.renderer.index_image(1.0, 10.0, 0.0, [])
    middle = cam.width // 2
    assert depth[middle] == pytest.approx(19.0, rel=1e-3)
    store, size = world.store, world.scene.wall_texture_size
    wall = world.scene.wall_offsets[0]
    column = index[:, middle]
    is_wall = (column >= wall) & (column < wall + store.levels * size * size)
    rows = np.nonzero(is_wall)[0]
    top = cam.horizon - cam.focal * (2.5 - cam.eye_height) / 19.0
    bottom = cam.horizon + cam.focal * cam.eye_height / 19.0
    assert abs(rows.min() - top) <= 1.0 and abs(rows.max() + 1 - bottom) <= 1.0


def test_a_flag_across_a_large_room_is_in_view() -> None:
    world = empty_world(side=20.0)
    world.add_object("flag", np.array([19.0, 19.0]), 0.05, (220, 30, 30))
    world.place_agent(np.array([0.6, 0.6]), math.atan2(18.4, 18.4))  # the diagonal: 26 m
    frame = world.render().astype(int)
    red = frame[..., 0] > frame[..., 1] + 30  # lit dimly from 26 m away, but red
    assert red.sum() >= 2 and abs(np.nonzero(red)[0].mean() - world.config.camera.horizon) < 4


def test_a_floor_mark_under_the_frame_is_not_seen() -> None:
    world = empty_world()
    near = world.config.camera.nearest_floor
    ahead = world.position + np.array([1.0, 0.0])
    assert not world.visible(world.position + np.array([near - 0.3, 0.0]), 0.2, on_floor=True)
    assert world.visible(world.position + np.array([near + 0.3, 0.0]), 0.2, on_floor=True)
    assert world.visible(ahead, 0.3, on_floor=False)  # an upright object at the same spot is seen


@pytest.mark.parametrize("camera", [{}, {"eye_height": 1.25, "pitch_deg": 0.0}])
def test_a_sprite_spans_the_rows_its_heights_and_depth_give(camera: dict) -> None:
    world = empty_world(camera)
    cam = world.config.camera
    texture = world.sprite_texture("trophy")  # on its pedestal: opaque down to its foot
    world.prepare()
    sprite = Sprite(6.0, 10.0, 0.3, 0.0, 1.3, texture)
    index, _ = world.renderer.index_image(1.0, 10.0, 0.0, [sprite])
    levels = world.store.levels
    shown = (index >= texture.offset) & (index < texture.offset + levels * texture.size)
    rows = np.nonzero(shown.any(axis=1))[0]
    depth = 5.0
    top = cam.horizon - cam.focal * (1.3 - cam.eye_height) / depth
    bottom = cam.horizon + cam.focal * cam.eye_height / depth
    assert rows.max() + 1 == pytest.approx(bottom, abs=1.0)  # the pedestal stands on the floor
    assert rows.min() >= top - 1.0  # the object's top (its texture has transparent margins)
