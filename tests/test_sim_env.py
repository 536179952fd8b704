"""The Gymnasium face: check_env, determinism, task rules, teachers."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import simulator_server
from simulator_server.config import FORWARD, TURN_LEFT
from simulator_server.env import EpisodeOver, NavigationEnv
from simulator_server.tasks import TASKS


@pytest.mark.parametrize("env_id", sorted(simulator_server.ENV_IDS))
def test_check_env_passes(env_id: str) -> None:
    env = gym.make(f"simulator_server:{env_id}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped, skip_render_check=False)
    assert env.observation_space.shape == (90, 120, 3)
    assert env.action_space.n == 4


def test_top_render_mode() -> None:
    env = gym.make("simulator_server:ActiveNav/ReachFlag-v1", render_mode="top")
    env.reset(seed=0)
    top = env.render()
    assert top.ndim == 3 and top.shape[2] == 3 and max(top.shape[:2]) <= 256


def rollout_hash(task: str, seed: int, steps: int = 60) -> str:
    env = NavigationEnv(task)
    frame, _ = env.reset(seed=seed)
    digest = hashlib.sha256(frame.tobytes())
    rng = np.random.default_rng(seed)
    for a in rng.integers(0, 4, steps):
        frame, _, terminated, truncated, info = env.step(a)
        digest.update(frame.tobytes())
        digest.update(repr(info["pose"]).encode())
        if terminated or truncated:
            frame, _ = env.reset(seed=seed + 1)
    return digest.hexdigest()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_same_seed_same_pixels_and_other_seed_other_pixels(task: str) -> None:
    assert rollout_hash(task, 4) == rollout_hash(task, 4)
    assert rollout_hash(task, 4) != rollout_hash(task, 5)


def test_rollouts_are_identical_across_processes() -> None:
    code = (
        "from tests.test_sim_env import rollout_hash; from simulator_server.tasks import TASKS;"
        "print(' '.join(rollout_hash(t, 9) for t in sorted(TASKS)))"
    )
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]  # fmt: skip
    assert runs[0] == runs[1]
    assert runs[0].split() == [rollout_hash(t, 9) for t in sorted(TASKS)]


def play_teacher(env: NavigationEnv, seed: int, mode: str = "memory") -> dict:
    env.reset(seed=seed, options={"teacher": mode})
    while True:
        _, _, terminated, truncated, info = env.step(env.teacher_action())
        if terminated or truncated:
            return info


@pytest.mark.parametrize("task", ["reach_flag", "follow_line", "reach_correct_object"])
@pytest.mark.parametrize("mode", ["memory", "visual"])
def test_teacher_succeeds_on_seeded_rounds(task: str, mode: str) -> None:
    env = NavigationEnv(task)
    results = [play_teacher(env, seed, mode)["success"] for seed in range(12)]
    assert all(results), results


def test_teacher_eats_disks() -> None:
    env = NavigationEnv("eat_disks")
    info = play_teacher(env, 3)
    assert info["score"] >= 3 and info["frames"] == env.time_limit


def test_teacher_never_goes_backward_and_labels_come_with_steps() -> None:
    env = NavigationEnv("reach_correct_object")
    _, info = env.reset(seed=2, options={"label": True})
    label = info["teacher_action"]
    for _ in range(100):
        assert label != 1
        _, _, terminated, truncated, info = env.step(label)
        if terminated or truncated:
            assert "teacher_action" not in info
            break
        label = info["teacher_action"]
        assert label == env.teacher_action()


def test_leaving_the_line_fails_the_round() -> None:
    env = NavigationEnv("follow_line")
    env.reset(seed=1)
    for _ in range(30):
        env.step(TURN_LEFT)  # face off the band
    for _ in range(30):
        _, reward, terminated, _, info = env.step(FORWARD)
        if terminated:
            break
    assert terminated and not info["success"] and "left_line" in info["events"] and reward <= -1


def test_touching_the_wrong_object_fails_the_round() -> None:
    env = NavigationEnv("reach_correct_object")
    for seed in range(20):
        env.reset(seed=seed)
        # walk straight at the wrong object, with the teacher's steering rule
        for _ in range(500):
            _, reward, terminated, _, info = env.step(env.teacher.steer(env.task.wrong.position))
            if terminated:
                break
        if not info["success"]:  # the trophy may stand in the way on some seeds
            break
    assert terminated and not info["success"] and reward <= -1
    assert any(e.startswith("reached_") and e != "reached_trophy" for e in info["events"])


def test_stepping_after_the_end_is_an_error_not_a_penalty() -> None:
    env = NavigationEnv("reach_flag")
    env.reset(seed=0, options={"time_limit": 3})
    for _ in range(3):
        *_, truncated, info = env.step(TURN_LEFT)
    assert truncated and info["frames"] == 3
    with pytest.raises(EpisodeOver):
        env.step(TURN_LEFT)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"task": "fly"}, "unknown task"),
        ({"teacher": "psychic"}, "teacher mode"),
        ({"render_mode": "x"}, "render_mode"),
    ],
)
def test_bad_construction_is_a_clear_error(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        NavigationEnv(**{"task": "reach_flag", **kwargs})


def test_bad_reset_options_and_actions_are_clear_errors() -> None:
    env = NavigationEnv("reach_flag")
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"colour": "blue"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"not in 0\.\.3"):
        env.step(7)


@pytest.mark.parametrize("mode", ["memory", "visual"])
def test_labels_say_which_target_the_teacher_heads_for_and_since_when_it_is_out_of_view(mode: str) -> None:
    """`teacher_goal` is the known (memory) or visible (visual) target the teacher's action heads for, its
    distance and bearing, whether the frame shows it and the frames since it last did, counted here
    independently."""
    env = NavigationEnv("eat_disks", teacher=mode, label=True)
    _, info = env.reset(seed=11)
    heading = 0
    for _ in range(60):  # only with the `goal` option
        _, _, _, _, info = env.step(info["teacher_action"])
        assert "teacher_goal" not in info
        heading += not info["teacher_searching"]
    assert heading > 0
    _, info = env.reset(seed=11, options={"goal": True})
    rng = np.random.default_rng(0)
    last_seen: dict[int, int] = {}
    views: dict[str, int] = {"in_view": 0, "unseen": 0}
    while True:
        assert env.teacher is not None and env.task is not None
        targets = env.task.targets()
        for t in targets:
            if env.world.visible(t.position, t.half_width, t.on_floor):
                last_seen[t.key] = info["frames"]
        goal = info.get("teacher_goal")
        assert (goal is None) == info["teacher_searching"]
        if goal is not None:
            p = env.world.position
            (target,) = [t for t in targets if abs(float(np.linalg.norm(t.position - p)) - goal["distance"]) < 1e-9]
            pool = env.teacher.known if mode == "memory" else {t.key for t in targets if t.key in last_seen}
            assert target.key in pool
            d = target.position - p
            turn = math.degrees(math.atan2(d[1], d[0])) - info["pose"]["heading_deg"]  # left of the heading: +
            assert goal["bearing"] == pytest.approx(math.radians((turn + 180) % 360 - 180), abs=1e-6)
            assert goal["in_view"] == (last_seen.get(target.key) == info["frames"])
            assert goal["unseen_frames"] == info["frames"] - last_seen[target.key]
            views["in_view" if goal["in_view"] else "unseen"] += 1
        # the teacher's action, but a third of the time a turn: targets leave the view and are remembered
        action = info["teacher_action"] if rng.random() > 0.33 else TURN_LEFT
        _, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert views["in_view"] > 20
    assert (views["unseen"] > 20) if mode == "memory" else views["unseen"] == 0  # the visual teacher sees its goal


# --- an environment libraries can use unchanged ----------------------------------------------------------


@pytest.mark.parametrize("task", ["reach_flag", "eat_disks", "reach_correct_object"])
def test_the_teacher_is_a_pure_query(task: str) -> None:
    def labels(calls: int) -> list[int]:
        env = NavigationEnv(task, teacher="visual")
        env.reset(seed=6)
        out = []
        for _ in range(150):
            answers = {env.teacher_action() for _ in range(calls)}
            assert len(answers) == 1
            out.append(answers.pop())
            _, _, terminated, truncated, _ = env.step(out[-1])
            if terminated or truncated:
                break
        return out

    assert labels(1) == labels(4)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_every_observation_of_a_vector_env_comes_with_its_label(mode: str) -> None:
    envs = gym.make_vec("simulator_server:ActiveNav/FollowLine-v1", num_envs=2, vectorization_mode=mode,
                        label=True, teacher="visual")  # fmt: skip
    try:
        _, infos = envs.reset(seed=[3, 4])
        assert infos["_teacher_action"].all()
        rng = np.random.default_rng(0)
        ended = 0
        for _ in range(200):  # forward and left turns leave the band quickly: many auto-resets
            _, _, terminated, truncated, infos = envs.step(rng.choice(4, 2, p=[0.6, 0.0, 0.4, 0.0]))
            done = terminated | truncated
            ended += int(done.sum())
            labelled = infos.get("_teacher_action", np.zeros(2, dtype=bool))
            np.testing.assert_array_equal(labelled, ~done)  # a terminal observation needs none
        assert ended >= 2
    finally:
        envs.close()


def test_the_final_step_says_is_success_where_the_task_has_success() -> None:
    env = gym.make("simulator_server:ActiveNav/ReachFlag-v1", label=True)
    _, info = env.reset(seed=2)
    assert "is_success" not in info
    while True:
        _, _, terminated, truncated, info = env.step(info["teacher_action"])
        if terminated or truncated:
            break
        assert "is_success" not in info
    assert info["is_success"] is True and terminated
    env.reset(seed=2, options={"time_limit": 2})
    env.step(TURN_LEFT)
    *_, truncated, info = env.step(TURN_LEFT)
    assert truncated and info["is_success"] is False
    disks = NavigationEnv("eat_disks")
    disks.reset(seed=0, options={"time_limit": 1})
    *_, info = disks.step(TURN_LEFT)
    assert "is_success" not in info


def test_the_task_rules_are_the_env_docstring() -> None:
    env = gym.make("simulator_server:ActiveNav/ReachCorrectObject-v1")
    doc = type(env.unwrapped).__doc__
    assert "Reach the trophy" in doc and "Version history" in doc and "Discrete(4)" in doc


def test_the_top_down_view_has_one_shape_for_every_round() -> None:
    shapes = set()
    for task in TASKS:
        env = NavigationEnv(task, render_mode="top")
        for seed in range(4):
            env.reset(seed=seed)
            shapes.add(env.render().shape)
            shapes.add((*env.render_top(200).shape[:2], 0))
    assert shapes == {(256, 256, 3), (200, 200, 0)}


def luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def test_black_disks_stand_out_from_every_floor_palette() -> None:
    from simulator_server import textures as tx
    from simulator_server.tasks import EatDisks

    disk = luminance(np.array(EatDisks.Params().disk_colour))
    darkest = []
    for colour in range(len(tx.FLOOR_COLOURS)):
        for style in range(tx.FLOOR_STYLES):
            for variant in range(tx.VARIANTS):
                darkest.append(luminance(tx.texture_for(("floor", colour, style, variant))).min())
    # the darkest floor texel is several times the disk's luminance, on every palette and style
    assert min(darkest) / disk > 5.0


GOLDEN = json.loads((Path(__file__).parent / "golden_frames.json").read_text())


def golden_hashes(task: str, seed: int) -> list[str]:
    """SHA-256 of the first frame and of the frame after 40 teacher steps (at most)."""
    env = NavigationEnv(task)
    frame, _ = env.reset(seed=seed)
    out = [hashlib.sha256(frame.tobytes()).hexdigest()[:16]]
    for _ in range(40):
        frame, _, terminated, truncated, _ = env.step(env.teacher_action())
        if terminated or truncated:
            break
    out.append(hashlib.sha256(frame.tobytes()).hexdigest()[:16])
    return out


@pytest.mark.parametrize("key", sorted(GOLDEN["frames"]))
def test_frames_match_the_committed_golden_hashes(key: str) -> None:
    """Any change to any pixel of the world shows here: then bump WORLD_VERSION and task versions, and
    regenerate with `python -m tests.test_sim_env` (and retrain what was trained on the old frames)."""
    task, seed = key.rsplit(":", 1)
    assert GOLDEN["world_version"] == simulator_server.WORLD_VERSION
    assert golden_hashes(task, int(seed)) == GOLDEN["frames"][key]


if __name__ == "__main__":
    frames = {f"{task}:{seed}": golden_hashes(task, seed) for task in sorted(TASKS) for seed in (0, 1, 2)}
    path = Path(__file__).parent / "golden_frames.json"
    path.write_text(json.dumps({"world_version": simulator_server.WORLD_VERSION, "frames": frames}, indent=1) + "\n")
    print(f"wrote {len(frames)} golden entries to {path}")


def test_the_teacher_policy_answers_for_every_sub_environment() -> None:
    from simulator_server.expert import TeacherPolicy

    envs = gym.make_vec("simulator_server:ActiveNav/ReachFlag-v1", num_envs=3, vectorization_mode="sync", label=True)
    policy = TeacherPolicy(envs)
    obs, infos = envs.reset(seed=[0, 1, 2])
    for _ in range(200):
        actions, state = policy(obs)
        assert state is None
        np.testing.assert_array_equal(
            actions[infos["_teacher_action"]], infos["teacher_action"][infos["_teacher_action"]]
        )
        obs, _, terminated, truncated, infos = envs.step(actions)
        if (terminated | truncated).any():
            policy(obs)  # a sub-environment whose next step is an auto-reset answers too
    envs.close()
    with pytest.raises(TypeError, match="neither"):
        TeacherPolicy(object())


def test_a_visual_teacher_that_loses_its_target_round_an_obstacle_walks_elsewhere() -> None:
    # seed 89: the way round the wrong object leads out of view of the trophy; without the rule it turned
    # in place for ever (lost, full turn, seen again, lost...)
    info = play_teacher(NavigationEnv("reach_correct_object", render=False), 89, "visual")
    assert info["success"] and info["frames"] < 500


@pytest.mark.parametrize(("task", "workers"), [("follow_line", 1), ("eat_disks", 1), ("follow_line", 3)])
def test_the_native_vector_env_returns_what_separate_envs_return(task: str, workers: int) -> None:
    from simulator_server.vector_env import NavigationVectorEnv

    env_id = f"simulator_server:ActiveNav/{TASKS[task].gym_name}-v1"
    native = gym.make_vec(env_id, num_envs=4, vectorization_mode="vector_entry_point", label=True, workers=workers)
    separate = gym.make_vec(env_id, num_envs=4, vectorization_mode="sync", label=True)
    assert isinstance(native, NavigationVectorEnv)
    assert native.unwrapped.workers == workers  # 3 shards of 4: sizes 1, 2, 1 (two worker processes)
    try:
        assert native.observation_space == separate.observation_space
        got, want = native.reset(seed=[1, 2, 3, 4]), separate.reset(seed=[1, 2, 3, 4])
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1]["teacher_action"], want[1]["teacher_action"])
        rng = np.random.default_rng(1)
        ended = 0
        for _ in range(120):
            actions = rng.choice(4, 4, p=[0.6, 0.0, 0.4, 0.0])
            got, want = native.step(actions), separate.step(actions)
            for a, b in zip(got[:4], want[:4], strict=True):
                np.testing.assert_array_equal(a, b)
            assert_infos_equal(got[4], want[4])
            ended += int((got[2] | got[3]).sum())
        assert task == "eat_disks" or ended >= 2
    finally:
        native.close()
        separate.close()


def test_a_vector_env_on_worker_processes_answers_calls_raises_their_errors_and_stops_them() -> None:
    from simulator_server.vector_env import NavigationVectorEnv, auto_workers

    assert auto_workers(2, cores=2) == 1 and auto_workers(16, cores=2) == 2 and auto_workers(16, cores=1) == 1
    with pytest.raises(ValueError, match=r"workers must be in 1\.\.num_envs"):
        NavigationVectorEnv("reach_flag", 2, workers=3)
    envs = NavigationVectorEnv("reach_flag", 4, label=True, workers=2)
    processes = [process for process, _ in envs._remote]
    try:
        _, info = envs.reset(seed=10)
        assert envs.call("teacher_action") == tuple(info["teacher_action"])
        assert envs.get_attr("task_name") == ("reach_flag",) * 4
        with pytest.raises(AttributeError, match="no_such_method"):
            envs.call("no_such_method")  # raised in a worker, re-raised here; the worker goes on
        assert len(envs.step([0, 0, 0, 0])[0]) == 4
        processes[0].kill()
        processes[0].join()
        with pytest.raises(RuntimeError, match=r"worker 1 .* died"):
            envs.step([0, 0, 0, 0])
    finally:
        envs.close()
    assert not any(process.is_alive() for process in processes)


def assert_infos_equal(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for key, value in want.items():
        if isinstance(value, dict):
            assert_infos_equal(got[key], value)
        else:
            assert got[key].dtype == value.dtype and got[key].shape == value.shape, key
            assert [repr(x) for x in got[key].tolist()] == [repr(x) for x in value.tolist()], key


def test_merge_infos_builds_what_gymnasiums_add_info_builds() -> None:
    from gymnasium.vector import SyncVectorEnv

    from protocol.vector import merge_infos

    env = NavigationEnv("eat_disks", label=True)
    _, first = env.reset(seed=4)
    infos = [first]
    for action in (0, 2, 0, 0):
        infos.append(env.step(action)[4])
    # keys some environments lack, a key first seen after the first environment, and unusual values
    infos[1] = {**infos[1], "is_success": False, "extra": {"nested": np.float32(2.5)}}
    infos[3] = {k: v for k, v in infos[3].items() if k != "teacher_action"}
    infos[4] = {**infos[4], "events": ["collision", "ate"], "array": np.arange(3), "final_obs": np.zeros(2)}
    gym_env = SyncVectorEnv([lambda: NavigationEnv("reach_flag")] * len(infos))
    try:
        want: dict = {}
        for i, info in enumerate(infos):
            want = gym_env._add_info(want, info, i)
    finally:
        gym_env.close()
    assert_infos_equal(merge_infos(infos, len(infos)), want)


def test_marks_in_view_are_counted_from_the_renderer() -> None:
    from activenav_research.visibility import marks_in_view
    from simulator_server.timelimits import measure

    frames, shown = marks_in_view("follow_line", "memory", 3)
    assert frames > 50 and shown == frames  # the band is in every frame of the teacher's round
    frames, shown = marks_in_view("reach_flag", "memory", 3)
    assert frames > 0 and shown == 0  # no floor marks in reach_flag
    summary = measure("follow_line", "memory", 2, 0, 400, workers=1)
    assert summary["success_rate"] == 1.0 and 0 < summary["longest_success_frames"] <= 250


@pytest.mark.parametrize("goal", [False, True])
def test_the_labelled_bench_plays_the_teachers_rounds(goal: bool) -> None:
    """`simulator-server bench`'s labelled figure runs (the teacher acting on its own labels, resets inside)."""
    from simulator_server.bench import labelled
    from simulator_server.config import WorldConfig

    assert labelled("eat_disks", 0.3, WorldConfig(), goal=goal) > 0
