"""`activenav-research ensemble`: separately trained memories on one frozen encoder, played as one model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from activenav_research.cli import main as research_main
from activenav_research.ensemble import ensemble_models
from prediction_server.modelfile import ModelSpec, load_model, save_model
from prediction_server.networks import DEFAULT_ACTIONS, build_network
from prediction_server.train_recurrent import encoder_from

WORLD = {"version": 2}


def member_file(path: Path, seed: int, encoder_seed: int = 0, network: str = "rgb_gru_track",
                world: dict | None = None) -> Path:  # fmt: skip
    """A `network` with memory weights of `seed` on the encoder of `encoder_seed` (one encoder for every file of
    one `encoder_seed`, as `train --init M --encoder-only` leaves it)."""
    torch.manual_seed(encoder_seed)
    encoder = build_network(network).state_dict()
    torch.manual_seed(1000 + seed)
    net = build_network(network)
    net.load_state_dict({k: encoder[k] if k.startswith(("features.", "head.1.")) else v
                         for k, v in net.state_dict().items()})  # fmt: skip
    spec = ModelSpec(network, {}, (90, 120), DEFAULT_ACTIONS, {"command": f"member {seed}", "best_epoch": seed},
                     world or WORLD)  # fmt: skip
    save_model(path, net, spec)
    return path


def test_an_ensemble_plays_its_members_average_policy_and_feeds_every_member_the_action_taken(tmp_path: Path) -> None:
    from prediction_server.inference import Model

    a, b = member_file(tmp_path / "a.st", 1), member_file(tmp_path / "b.st", 2)
    summary = ensemble_models([str(a), str(b)], str(tmp_path / "ab.st"))
    net, spec, version = load_model(tmp_path / "ab.st")
    assert summary["version"] == version and summary["heads"] == 2 and spec.hyperparameters["heads"] == 2
    assert net.state_size == 2 * (2 * 128) + 3 and spec.world == WORLD
    assert [m["command"] for m in spec.training["ensemble"]] == ["member 1", "member 2"]
    members = [load_model(p)[0].eval() for p in (a, b)]
    net.eval()
    codes = torch.randn(2, 9, 500) * 3
    with torch.no_grad():
        # teacher-forced (training): each member is its own file, weight for weight
        y = torch.tensor([[0, 1, 2, 2, 1, 0, 0, 1, 2], [2, 2, 2, 1, 1, 1, 0, 0, -100]])
        logits, reads, _ = net.member_outputs(codes, actions=y)
        for i, m in enumerate(members):
            own, own_reads, _ = m.member_outputs(codes, actions=y)
            torch.testing.assert_close(logits[i], own[0], rtol=0, atol=1e-6)
            torch.testing.assert_close(reads[i], own_reads[0], rtol=0, atol=1e-6)
        # playing: the log of the members' mean policy, whose argmax every member reads as the action taken
        played, end = net.sequence(codes)
        states: list[torch.Tensor | None] = [None, None]
        taken = torch.zeros(2, 3)
        own_choice_differs = False
        for t in range(codes.shape[1]):
            rows = []
            for i, m in enumerate(members):
                state = states[i]
                given = None if state is None else torch.cat([state[:, :-3], taken], dim=-1)
                row, states[i] = m.sequence(codes[:, t : t + 1], given)
                rows.append(row[:, 0])
                own_choice_differs |= bool((row[:, 0].argmax(-1) != played[:, t].argmax(-1)).any())
            mean = torch.stack([r.log_softmax(-1) for r in rows]).logsumexp(0) - math.log(2)
            torch.testing.assert_close(played[:, t], mean, rtol=0, atol=1e-5)
            taken = torch.nn.functional.one_hot(mean.argmax(-1), 3).float()
        assert own_choice_differs  # the members disagree somewhere: the test tells the ensemble from a member
        expected = torch.cat([states[0][:, :-3], states[1][:, :-3], taken], dim=-1)  # type: ignore[index]
        torch.testing.assert_close(end, expected, rtol=0, atol=1e-5)
    # served a frame at a time, it answers as it plays a whole round
    model = Model.from_file(tmp_path / "ab.st", "fp32")
    frames = np.random.default_rng(0).integers(0, 255, (10, 90, 120, 3), dtype=np.uint8)
    state, served = None, []
    for frame in frames:
        prediction = model.predict(frame[None], state)
        state = prediction.state
        served.append(prediction.actions[0])
    with torch.no_grad():
        whole, end = net.sequence(net.encode(model.preprocess(frames))[None])
    assert served == [spec.action_names[i] for i in whole[0].argmax(-1).tolist()]
    torch.testing.assert_close(torch.as_tensor(state), end, rtol=1e-4, atol=1e-5)


def test_an_ensemble_of_ensembles_and_of_plain_memories(tmp_path: Path) -> None:
    a, b, c = (member_file(tmp_path / f"{n}.st", s) for n, s in (("a", 1), ("b", 2), ("c", 3)))
    ensemble_models([str(a), str(b)], str(tmp_path / "ab.st"))
    summary = ensemble_models([str(tmp_path / "ab.st"), str(c)], str(tmp_path / "abc.st"), "float16")
    net, spec, _ = load_model(tmp_path / "abc.st")
    assert summary["heads"] == 3 and net.heads == 3 and net.state_size == 3 * 256 + 3
    source = load_model(c)[0].state_dict()
    for key in ("track_out.weight", "gru.weight_hh_l0"):  # member 2 is c's, stored in float16
        torch.testing.assert_close(net.state_dict()[f"members.2.{key}"], source[key].half().float())
    plain = [member_file(tmp_path / f"g{s}.st", s, network="rgb_gru") for s in (1, 2)]
    ensemble_models([str(p) for p in plain], str(tmp_path / "g.st"))
    net, spec, _ = load_model(tmp_path / "g.st")
    assert spec.network == "rgb_gru_ensemble" and net.heads == 2 and net.state_size == 256


def test_an_ensemble_refuses_what_does_not_fit(tmp_path: Path) -> None:
    a = str(member_file(tmp_path / "a.st", 1))
    out = str(tmp_path / "out.st")
    cases = [
        ([a], "two or more models"),
        ([a, str(member_file(tmp_path / "e.st", 2, encoder_seed=5))], "frozen encoder is not"),
        ([a, str(member_file(tmp_path / "g.st", 2, network="rgb_gru"))], "one network only"),
        ([a, str(member_file(tmp_path / "w.st", 2, world={"version": 1}))], "trained on world"),
    ]
    for paths, message in cases:
        with pytest.raises(ValueError, match=message):
            ensemble_models(paths, out)
    torch.manual_seed(0)
    save_model(tmp_path / "cnn.st", build_network("rgb_cnn"), ModelSpec("rgb_cnn", world=WORLD))
    learnt = [str(member_file(tmp_path / f"{n}.st", 1, network=n)) for n in ("rgb_gru_fc", "rgb_gru_track_fc")]
    for other in (str(tmp_path / "cnn.st"), *learnt):
        with pytest.raises(ValueError, match="members share one frozen encoder"):
            ensemble_models([other, a], out)
    with pytest.raises(ValueError, match="members share one frozen encoder"):  # an fc layer each: no one encoder
        ensemble_models([learnt[1], str(member_file(tmp_path / "fc2.st", 2, network="rgb_gru_track_fc"))], out)
    assert not Path(out).exists()
    # an ensemble gives a one-member network its encoder, as any other recurrent network does; going on with
    # the same ensemble network of another size says what to do instead
    ensemble_models([a, str(member_file(tmp_path / "b.st", 2))], str(tmp_path / "ab.st"))
    spec = ModelSpec("rgb_gru_track", {}, (90, 120), DEFAULT_ACTIONS)
    assert encoder_from(str(tmp_path / "ab.st"), spec.build(), spec)[2] == "encoder"
    bigger = ModelSpec("rgb_gru_track_ensemble", {"heads": 3}, (90, 120), DEFAULT_ACTIONS)
    with pytest.raises(ValueError, match=r"of 2 members .* encoder_only"):
        encoder_from(str(tmp_path / "ab.st"), bigger.build(), bigger)


def test_the_ensemble_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a, b = member_file(tmp_path / "a.st", 1), member_file(tmp_path / "b.st", 2)
    out, report = tmp_path / "ab.st", tmp_path / "ab.json"
    assert research_main(["ensemble", str(a), str(b), "--out", str(out), "--json", str(report)]) == 0
    summary = json.loads(report.read_text())
    assert summary["heads"] == 2 and summary["members"] == [load_model(p)[2] for p in (a, b)]
    assert load_model(out)[2] == summary["version"] and summary["bytes"] == out.stat().st_size
    assert "rgb_gru_track_ensemble of 2 members" in capsys.readouterr().out
    assert research_main(["ensemble", str(a), "--out", str(tmp_path / "x.st")]) == 1
    assert "two or more models" in capsys.readouterr().err
