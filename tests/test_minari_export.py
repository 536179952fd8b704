"""`agent-client export --minari`: a collected data set as a Minari data set, its rounds replayed from their
seeds and checked, read back by Minari's own `load_dataset` (the `minari` extra; skipped without it)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

minari = pytest.importorskip("minari")

from agent_client.collect import collect  # noqa: E402
from agent_client.launcher import Stack  # noqa: E402
from agent_client.minari_export import datasets_path, export_minari, rounds_of  # noqa: E402
from agent_client.policy_eval import ENV_ACTIONS as ACTIONS  # noqa: E402
from protocol.dataset import DatasetWriter  # noqa: E402


def test_a_collected_data_set_exports_to_minari_and_loads_there(tmp_path: Path) -> None:
    data, out = tmp_path / "flag", tmp_path / "minari"
    with Stack(None) as stack:
        collect(
            [stack.simulator], task="reach_flag", frames=150, out=str(data), seed=7, keep=0.5, agents=2, progress=False
        )
        result = export_minari(str(data), str(out), sim=stack.simulator, progress=False)
        # a frame no replay of its seed shows is refused, as are rounds another policy drove (noise)
        forged = tmp_path / "forged"
        with DatasetWriter(forged, action_names=ACTIONS, frame_shape=(90, 120, 3), world={"version": 2}) as writer:
            writer.add(np.zeros((90, 120, 3), np.uint8), 2, task="reach_flag", source="demo", seed=7, episode=0,
                       step=0)  # fmt: skip
        with pytest.raises(ValueError, match="replays otherwise: 0 of its 1 stored frames"):
            export_minari(str(forged), str(tmp_path / "other"), sim=stack.simulator, progress=False)
        collect([stack.simulator], task="reach_flag", frames=30, out=str(tmp_path / "noisy"), seed=7, noise=0.3,
                progress=False)  # fmt: skip
        with pytest.raises(ValueError, match="another policy drove"):
            export_minari(str(tmp_path / "noisy"), str(tmp_path / "other"), sim=stack.simulator, progress=False)
    rounds = rounds_of(str(data))
    assert result["episodes"] == len(rounds) >= 1 and result["checked_frames"] == sum(len(r["steps"]) for r in
                                                                                      rounds.values())  # fmt: skip
    with datasets_path(str(out)):
        dataset = minari.load_dataset(result["dataset_id"])
        episodes = list(dataset.iterate_episodes())
    assert len(episodes) == len(rounds) and sum(len(e.actions) for e in episodes) == result["steps"]
    first = min(rounds)
    episode = episodes[0]
    assert episode.observations.shape[1:] == (90, 120, 3) and episode.observations.dtype == np.uint8
    replayed = [(obs, ACTIONS[int(a)]) for obs, a in zip(episode.observations, episode.actions, strict=False)]
    stored = [rounds[first]["steps"][k] for k in sorted(rounds[first]["steps"])]
    at = iter(replayed)  # every stored frame and label is in the episode, in order
    assert all(any(np.array_equal(f, frame) and a == label for f, a in at) for frame, label in stored)
    assert np.array_equal(episode.infos["teacher_action"], episode.actions)
    assert episode.terminations[-1] or episode.truncations[-1]
