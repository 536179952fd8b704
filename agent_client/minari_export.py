"""`agent-client export DATA --minari DIR`: a data set of ours as a Minari data set (Farama's format for offline
data, which Minari's loaders and the offline-RL libraries built on it read); the `minari` extra.

Our data sets store the frames that `--keep` kept and the teacher's labels, but no rewards or terminations.
The world is deterministic, so each round is played again on a simulator server from its seed, the teacher
driving as it did: every frame, reward, termination and truncation comes back, and every stored frame and
label is checked against the replay (a round that differs is refused: collected with another teacher, time
limit or world). Rounds another policy drove (`--noise`, DAgger) cannot be replayed and are refused.

Each Minari episode holds `observations` (T + 1, 90, 120, 3) uint8, `actions` (T,) in the environment's
`Discrete(4)` (0 forward, 1 backward, 2 turn_left, 3 turn_right), `rewards`, `terminations`, `truncations`,
and `infos["teacher_action"]`, the teacher's label of each frame (the action taken here: the teacher drove).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from typing import Any

import numpy as np
from tqdm import tqdm

from agent_client.remote_env import RemoteEnv
from protocol.dataset import iter_shards, read_manifest


def rounds_of(data: str) -> dict[int, dict[str, Any]]:
    """The data set's rounds by episode: task, seed, and the stored frames {sample order: (frame, label name)}
    (a data set's `step` counts the frames it kept of a round, not the round's frames)."""
    manifest = read_manifest(data)
    if manifest.get("taken") or manifest.get("noise"):
        raise ValueError(f"{data} holds rounds another policy drove (noise or DAgger), which cannot be replayed "
                         "from their seeds: export a data set the teacher drove")  # fmt: skip
    names = manifest["action_names"]
    rounds: dict[int, dict[str, Any]] = {}
    for shard in iter_shards(data):
        for i in range(len(shard)):
            one = rounds.setdefault(int(shard.episode[i]), {"task": str(shard.task[i]), "seed": int(shard.seed[i]),
                                                            "steps": {}})  # fmt: skip
            one["steps"][int(shard.step[i])] = (shard.frames[i], names[int(shard.actions[i])])
    if not rounds:
        raise ValueError(f"{data} holds no rounds")
    return rounds


@contextlib.contextmanager
def datasets_path(directory: str) -> Iterator[None]:
    """Minari reads and writes its data sets under `$MINARI_DATASETS_PATH`: `directory`, for this block."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(directory)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def _replay(env: RemoteEnv, episode: int, one: dict[str, Any], data: str) -> Any:
    """One round played again, the teacher driving, as a Minari episode buffer; its stored frames checked."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    frame, info = env.reset(seed=one["seed"])
    # the stored frames, in order, are a subsequence of the replay's (`--keep` kept each with a chance)
    stored = [one["steps"][k] for k in sorted(one["steps"])]
    frames, actions, rewards, terminations, truncations = [frame], [], [], [], []
    matched, done = 0, False
    while not done:
        action = info["teacher_action"]
        if matched < len(stored) and stored[matched][1] == env.link.actions[action]:  # the env's Discrete(4)
            matched += int(np.array_equal(stored[matched][0], frame))
        frame, reward, terminated, truncated, info = env.step(action)
        frames.append(frame)
        actions.append(action)
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
        done = terminated or truncated
    if matched < len(stored):
        raise ValueError(f"{data}: round {episode} (seed {one['seed']}) replays otherwise: {matched} of its "
                         f"{len(stored)} stored frames found in {len(actions)} replayed ones; collected with another "
                         "teacher (--teacher), time limit or world?")  # fmt: skip
    return EpisodeBuffer(id=episode, seed=one["seed"], observations=np.stack(frames), actions=np.array(actions),
                         rewards=rewards, terminations=terminations, truncations=truncations,
                         infos={"teacher_action": np.array(actions, dtype=np.int64)})  # fmt: skip


def export_minari(data: str, out: str, *, sim: str, dataset_id: str | None = None, teacher: str = "memory",
                  progress: bool = True) -> dict[str, Any]:  # fmt: skip
    """Write the data set at `data` as the Minari data set `dataset_id` (default `activenav/TASK-NAME-v0`) under
    `out`, replaying its rounds on the simulator at `sim` (the module docstring); its figures."""
    try:
        import minari
    except ImportError:
        raise ValueError("exporting to Minari needs the minari extra: pip install -e '.[minari]'") from None
    rounds = rounds_of(data)
    tasks = {r["task"] for r in rounds.values()}
    if len(tasks) != 1:
        raise ValueError(f"{data} holds rounds of several tasks {sorted(tasks)}: a Minari data set is of one env")
    task = tasks.pop()
    name = re.sub(r"[^a-z0-9_]+", "_", os.path.basename(os.path.abspath(data)).lower()).strip("_") or "data"
    dataset_id = dataset_id or f"activenav/{task}-{name}-v0"
    env = RemoteEnv(sim, task, teacher=teacher, label=True)
    buffers, checked, steps = [], 0, 0
    try:
        for episode in tqdm(sorted(rounds), desc=f"export {task}", unit="round", disable=not progress):
            one = rounds[episode]
            buffers.append(_replay(env, episode, one, data))
            checked += len(one["steps"])
            steps += len(buffers[-1].actions)
    finally:
        env.close()
    with datasets_path(out):
        minari.create_dataset_from_buffers(
            dataset_id, buffers, observation_space=env.observation_space, action_space=env.action_space,
            algorithm_name=f"ActiveNav {teacher} teacher", jpeg_encoding=False,
            description=f"ActiveNav {task}: the {teacher} teacher's rounds of {os.path.basename(data)}, replayed "
            "from their seeds",
        )  # fmt: skip
    return {"dataset_id": dataset_id, "path": os.path.abspath(out), "episodes": len(rounds), "steps": steps,
            "checked_frames": checked}  # fmt: skip
