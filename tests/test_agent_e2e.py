"""End to end with real processes: up, collect, train, hot swap, evaluate, faults, no process left behind."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent_client.cli import main as agent_main
from agent_client.collect import collect
from agent_client.evaluate import PredictorLost, evaluate, load_records
from agent_client.launcher import Stack
from agent_client.links import PredictorLink
from prediction_server.cli import main as prediction_main


def init_model(path: Path, network: str = "small_cnn", seed: int = 0) -> Path:
    """`prediction-server init`, run in this process (a process of its own would spend seconds importing torch)."""
    with contextlib.redirect_stdout(io.StringIO()):
        assert prediction_main(["init", "--network", network, "--out", str(path), "--seed", str(seed)]) == 0
    return path


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead too; the process may also vanish between the two looks
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def start_up(model: Path) -> tuple[subprocess.Popen[str], str, str]:
    proc = subprocess.Popen([sys.executable, "-m", "agent_client.cli", "up", "--model", str(model)],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None
    sim = proc.stdout.readline().split()[1]
    predictor = proc.stdout.readline().split()[1]
    assert proc.stdout.readline().startswith("ready")
    return proc, sim, predictor


def test_tiny_pipeline_with_real_processes(tmp_path: Path) -> None:
    models = tmp_path / "models"
    first = init_model(models / "first.safetensors")
    proc, sim, predictor = start_up(first)
    servers = children_of(proc.pid)
    assert len(servers) == 2
    try:
        data = tmp_path / "data"
        result = collect([sim], task="reach_flag", frames=300, seed=0, out=str(data), agents=2, progress=False)
        assert result["samples"] >= 300
        subprocess.run([sys.executable, "-m", "prediction_server.cli", "train", "--data", str(data), "--init",
                        str(first), "--out", str(models / "second.safetensors"), "--epochs", "1", "--quiet"],
                       check=True, capture_output=True)  # fmt: skip
        link = PredictorLink(predictor)
        before = link.model_info()["version"]
        swapped = link.load_model("second.safetensors")
        assert swapped["model"]["version"] != before and swapped["previous"]["version"] == before
        link.close()
        summary = evaluate([sim], predictor, task="reach_flag", rounds=3, seed=5, agents=2,
                           time_limit_fraction=0.1, out=str(tmp_path / "eval.jsonl"), progress=False)  # fmt: skip
        records = load_records(str(tmp_path / "eval.jsonl"))
        assert summary["rounds"] == len(records) == 3 and sorted(r.seed for r in records) == [5, 6, 7]
        assert summary["success_rate"] == sum(r.success for r in records) / 3
        assert all(r.frames <= summary["time_limit"] and r.teacher_frames <= summary["time_limit"] for r in records)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    deadline = time.monotonic() + 10
    while any(alive(p) for p in servers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in servers), "a server outlived agent-client up"


def test_servers_die_with_a_killed_launcher(tmp_path: Path) -> None:
    proc, _, _ = start_up(init_model(tmp_path / "m.safetensors"))
    servers = children_of(proc.pid)
    proc.kill()  # SIGKILL: no clean-up code runs in the launcher
    proc.wait(timeout=10)
    deadline = time.monotonic() + 15
    while any(alive(p) for p in servers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(p) for p in servers), "orphaned servers after SIGKILL of the launcher"


def test_predictor_killed_mid_evaluation_keeps_rounds_and_resume_continues(tmp_path: Path) -> None:
    model = init_model(tmp_path / "m.safetensors")
    out = tmp_path / "rounds.jsonl"
    with Stack(str(model)) as stack:
        predictor = stack.children[1].process

        def kill_after_two_rounds() -> None:
            while not out.exists() or len(out.read_text().splitlines()) < 2:
                time.sleep(0.005)
            predictor.kill()

        killer = threading.Thread(target=kill_after_two_rounds, daemon=True)
        killer.start()
        with pytest.raises(PredictorLost, match="--resume"):
            evaluate([stack.simulator], stack.predictor, task="reach_flag", rounds=12, seed=0, agents=1,
                     time_limit_fraction=0.1, out=str(out), progress=False)  # fmt: skip
        killer.join(timeout=10)
    kept = load_records(str(out))
    assert 2 <= len(kept) < 12
    with Stack(str(model)) as stack:
        done = evaluate([stack.simulator], stack.predictor, task="reach_flag", rounds=12, seed=0, agents=2,
                        time_limit_fraction=0.1, out=str(out), resume=True, progress=False)  # fmt: skip
    assert done["rounds"] == 12 and sorted(r.round for r in load_records(str(out))) == list(range(12))


def test_wrong_addresses_are_one_clear_line(capsys: pytest.CaptureFixture[str]) -> None:
    code = agent_main(["evaluate", "--task", "reach_flag", "--sim", "127.0.0.1:1", "--predictor", "127.0.0.1:1",
                       "--rounds", "1"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 1 and err.count("\n") == 0 and "cannot connect to 127.0.0.1:1" in err


def test_a_server_of_the_wrong_kind_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Stack(str(init_model(tmp_path / "m.safetensors"))) as stack:
        code = agent_main(["collect", "--task", "reach_flag", "--frames", "10", "--out", str(tmp_path / "d"),
                           "--sim", stack.predictor])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "is a 'predictor' server, expected 'simulator'" in err


def test_collect_is_resumable_and_reproducible(tmp_path: Path) -> None:
    with Stack(None) as stack:
        collect([stack.simulator], task="follow_line", frames=200, seed=3, out=str(tmp_path / "a"), agents=3,
                progress=False)  # fmt: skip
        collect([stack.simulator], task="follow_line", frames=100, seed=3, out=str(tmp_path / "b"), agents=1,
                progress=False)  # fmt: skip
        more = collect([stack.simulator], task="follow_line", frames=200, seed=3, out=str(tmp_path / "b"), agents=2,
                       resume=True, progress=False)  # fmt: skip
        # a noise collection made before data sets recorded the actions performed goes on without them
        first = collect([stack.simulator], task="follow_line", frames=60, seed=3, out=str(tmp_path / "n"), noise=0.2,
                        progress=False)  # fmt: skip
        manifest = json.loads((tmp_path / "n" / "manifest.json").read_text())
        assert manifest.pop("taken") is True
        (tmp_path / "n" / "manifest.json").write_text(json.dumps(manifest))
        older = collect([stack.simulator], task="follow_line", frames=first["samples"] + 1, seed=3,
                        out=str(tmp_path / "n"), noise=0.2, resume=True, progress=False)  # fmt: skip
    assert more["new_episodes"] >= 1 and older["new_episodes"] >= 1
    from protocol.dataset import load_dataset

    a, _ = load_dataset(tmp_path / "a")
    b, _ = load_dataset(tmp_path / "b")
    assert len(a) == len(b) and (a.frames == b.frames).all() and (a.actions == b.actions).all()
    assert a.taken is None and load_dataset(tmp_path / "n")[0].taken is None  # taken only where noise drove


def test_active_learning_runs_and_writes_its_curve(tmp_path: Path) -> None:
    model = init_model(tmp_path / "start.safetensors")
    with Stack(None) as stack:
        collect([stack.simulator], task="follow_line", frames=150, seed=0, out=str(tmp_path / "demo"),
                progress=False)  # fmt: skip
    run = tmp_path / "run"
    argv = ["active", "--task", "follow_line", "--model", str(model), "--data", str(tmp_path / "demo"),
            "--labels-per-iteration", "30", "--eval-rounds", "2", "--epochs", "1", "--beta", "0.5",
            "--out", str(run)]  # fmt: skip
    assert agent_main([*argv, "--iterations", "2"]) == 0
    state = json.loads((run / "state.json").read_text())
    assert [row["iteration"] for row in state["curve"]] == [0, 1, 2]
    base = state["curve"][0]["labels"]
    assert [row["labels"] for row in state["curve"]] == [base, base + 30, base + 60]  # the budget, exactly
    assert [row["queried"] for row in state["curve"]] == [0, 30, 30]
    assert (run / "curve.csv").exists() and (run / "curve.png").stat().st_size > 1000
    versions = {row["model_version"] for row in state["curve"]}
    assert len(versions) == 3  # each iteration hot-swapped a new model in
    page = (run / "report.html").read_text()
    assert "curve.png" in page and all(v in page for v in versions)
    assert len(list((run / "tensorboard").glob("events.out.tfevents.*"))) == 3  # one per curve point
    rounds = [len((run / row["rounds_file"]).read_text().splitlines()) for row in state["curve"]]
    assert rounds == [2, 2, 2]  # each point's rounds, kept for paired comparisons
    # a rerun with one more iteration goes on after the last (its settings, read back from JSON, are the same)
    assert agent_main([*argv, "--iterations", "3"]) == 0
    assert [row["iteration"] for row in json.loads((run / "state.json").read_text())["curve"]] == [0, 1, 2, 3]


def test_active_learning_refuses_single_frame_queries_for_a_recurrent_model(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    model = init_model(tmp_path / "start.safetensors", network="paper_gru")
    with Stack(None) as stack:
        collect([stack.simulator], task="follow_line", frames=60, seed=0, out=str(tmp_path / "demo"),
                progress=False)  # fmt: skip
    code = agent_main(["active", "--task", "follow_line", "--model", str(model), "--data", str(tmp_path / "demo"),
                       "--iterations", "1", "--labels-per-iteration", "10", "--eval-rounds", "1", "--epochs", "1",
                       "--out", str(tmp_path / "run")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "is a recurrent network (paper_gru)" in err and "every frame of the rounds" in err
    assert err.strip().endswith("suit it: dagger")


def test_active_learning_outlasts_the_servers_idle_timeout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Fine-tuning (a training process: seconds here, minutes at paper scale) outlasts both servers' idle
    timeout, so no connection may be held across it: the run opens its connections for each phase."""
    import agent_client.active as active
    from agent_client.active import ActiveConfig, run_active
    from agent_client.launcher import start_predictor, stop_process
    from protocol.thread import ServerThread
    from simulator_server.server import SimulatorServer

    idle = 2.0  # long beside a frame's requests on a loaded machine (0.5 s was not), short beside a fine-tune
    real_fine_tune = active.fine_tune

    def outlasting_fine_tune(*args: Any, **kwargs: Any) -> dict[str, Any]:
        """The real fine-tune, and then at least 1.5 idle timeouts since it began: what the test is about"""
        began = time.monotonic()
        result = real_fine_tune(*args, **kwargs)
        time.sleep(max(0.0, began + 1.5 * idle - time.monotonic()))
        return result

    monkeypatch.setattr(active, "fine_tune", outlasting_fine_tune)
    run = tmp_path / "run"
    run.mkdir()
    model = init_model(run / "start.safetensors")
    sim_thread = ServerThread(SimulatorServer(idle_timeout=idle))
    host, port = sim_thread.start()
    predictor = start_predictor(str(model), models_dir=str(run), extra=["--idle-timeout", str(idle)])
    try:
        sim = f"{host}:{port}"
        collect([sim], task="follow_line", frames=60, seed=0, out=str(tmp_path / "demo"), progress=False)
        cfg = ActiveConfig(task="follow_line", data=str(tmp_path / "demo"), run_dir=str(run), beta=0.5, iterations=2,
                           labels_per_iteration=20, eval_rounds=2, agents=2, epochs=1)  # fmt: skip
        curve = run_active(cfg, sim, predictor.address, str(model), progress=False)
    finally:
        stop_process(predictor.process)
        sim_thread.stop()
    assert [row["queried"] for row in curve] == [0, 20, 20]
    assert len({row["model_version"] for row in curve}) == 3


def test_a_dropped_simulator_session_is_reconnected_and_the_round_retried(tmp_path: Path) -> None:
    from protocol.thread import ServerThread
    from simulator_server.server import SimulatorServer

    sim_server = SimulatorServer()
    sim_thread = ServerThread(sim_server)
    host, port = sim_thread.start()
    dropped = threading.Event()

    def drop_one_session() -> None:
        while sim_server.counters["requests"] < 40:
            time.sleep(0.002)
        for conn in list(sim_server._connections):
            if conn.session is not None and (conn.session.client or "").startswith("evaluator"):
                sim_thread._loop.call_soon_threadsafe(conn.abort)  # the server drops the session mid-round
                dropped.set()
                return

    try:
        with Stack(str(init_model(tmp_path / "m.safetensors"))) as stack:
            threading.Thread(target=drop_one_session, daemon=True).start()
            summary = evaluate([f"{host}:{port}"], stack.predictor, task="reach_flag", rounds=4, seed=0, agents=1,
                               time_limit_fraction=0.1, out=str(tmp_path / "r.jsonl"), progress=False)  # fmt: skip
    finally:
        sim_thread.stop()
    assert dropped.is_set() and summary["rounds"] == 4
    assert sorted(r.round for r in load_records(str(tmp_path / "r.jsonl"))) == [0, 1, 2, 3]


def test_a_model_of_another_world_is_refused_with_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from prediction_server.modelfile import ModelSpec, save_model

    spec = ModelSpec("small_cnn", world={"version": 1})  # as every model trained before worlds were recorded
    path = tmp_path / "old.safetensors"
    save_model(path, spec.build(), spec)
    code = agent_main(["evaluate", "--task", "reach_flag", "--rounds", "2", "--model", str(path)])
    err = capsys.readouterr().err
    assert code == 1 and "trained on world {'version': 1}" in err and "retrain" in err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(("policy", "network"), [("argmax", "small_cnn"), ("sample", "small_cnn"),
                                                 ("argmax", "paper_gru"), ("sample", "rgb_gru_track")])  # fmt: skip
def test_lock_step_rounds_have_the_outcomes_of_rounds_played_one_by_one(tmp_path: Path, policy: str,
                                                                        network: str) -> None:  # fmt: skip
    """A recurrent model's memory is each slot's own in lock-step: the same outcomes as rounds played alone
    (a tracker played by draws told, on both paths, the action drawn where it was not its answer)."""
    from agent_client.links import SimLink
    from agent_client.lockstep import play_policy_round
    from agent_client.policy import Policy

    model = init_model(tmp_path / "m.safetensors", network=network, seed=3)
    with Stack(str(model)) as stack:
        lock_step = evaluate([stack.simulator], stack.predictor, task="follow_line", rounds=6, seed=40, agents=3,
                             policy=Policy.parse(policy), out=str(tmp_path / "r.jsonl"), progress=False)  # fmt: skip
        records = {r.round: r for r in load_records(str(tmp_path / "r.jsonl"))}
        assert {r.policy for r in records.values()} == {policy}
        other = "argmax" if policy == "sample" else "sample"  # rounds keep their policy: no mixing on resume
        with pytest.raises(ValueError, match=f"{policy} policy, not {other}"):
            evaluate([stack.simulator], stack.predictor, task="follow_line", rounds=7, seed=40,
                     policy=Policy.parse(other), out=str(tmp_path / "r.jsonl"), resume=True)  # fmt: skip
        sim, pred = SimLink(stack.simulator), PredictorLink(stack.predictor)
        for r in range(6):
            net = play_policy_round(sim, pred, "follow_line", 40 + r, sim.time_limit("follow_line"),
                                    policy=Policy.parse(policy))  # fmt: skip
            _, info = sim.reset("follow_line", 40 + r, label=True)
            while True:
                _, _, terminated, truncated, info = sim.step(info["teacher_action"])
                if terminated or truncated:
                    break
            got = records[r]
            assert (got.success, got.frames, got.collisions) == (net["success"], net["frames"], net["collisions"])
            assert (got.teacher_success, got.teacher_frames) == (info["success"], info["frames"])
        sim.close()
        pred.close()
    assert lock_step["rounds"] == 6 and lock_step["teacher_success_rate"] == 1.0 and lock_step["policy"] == policy


def test_lock_step_collection_records_what_rounds_played_one_by_one_record(tmp_path: Path) -> None:
    from agent_client.links import SimLink
    from agent_client.lockstep import play_teacher_round
    from protocol.dataset import load_dataset

    with Stack(None) as stack:
        collect([stack.simulator], task="reach_flag", frames=250, seed=11, out=str(tmp_path / "v"), agents=5,
                noise=0.1, noise_run=4, keep=0.5, progress=False)  # fmt: skip
        data, _ = load_dataset(tmp_path / "v")
        sim = SimLink(stack.simulator)
        for index in sorted(set(data.episode.tolist())):
            episode = play_teacher_round(sim, "reach_flag", 11 + index, "memory", index, noise=0.1, keep=0.5,
                                         noise_run=4)  # fmt: skip
            mine = data.episode == index
            assert (data.frames[mine] == np.stack(episode.frames)).all()
            assert [sim.actions[a] for a in data.actions[mine]] == episode.actions
            assert episode.taken is not None and [sim.actions[a] for a in data.taken[mine]] == episode.taken
        sim.close()
    assert data.taken is not None and (data.taken != data.actions).any()  # the noise: performed, not the label


def test_collection_with_goal_keeps_the_teachers_target_beside_the_same_frames(tmp_path: Path) -> None:
    """`collect --goal` stores, beside frames bit-identical to a collection without it, each frame's target as
    the in-process environment's teacher reports it."""
    from agent_client.lockstep import goal_row
    from protocol.dataset import load_dataset
    from simulator_server.env import NavigationEnv

    with Stack(None) as stack:
        for name, goal in (("goal", True), ("plain", False)):
            collect([stack.simulator], task="eat_disks", frames=900, seed=21, out=str(tmp_path / name), agents=2,
                    goal=goal, progress=False)  # fmt: skip
    with_goal, manifest = load_dataset(tmp_path / "goal")
    plain, _ = load_dataset(tmp_path / "plain")
    assert manifest["goal"] is True and plain.goal is None and with_goal.goal is not None
    assert (with_goal.frames == plain.frames).all() and (with_goal.actions == plain.actions).all()
    env = NavigationEnv("eat_disks", teacher="memory", label=True)
    for index in sorted(set(with_goal.episode.tolist())):
        _, info = env.reset(seed=21 + index, options={"goal": True})
        want = []
        while True:
            want.append(goal_row(info.get("teacher_goal")))
            _, _, terminated, truncated, info = env.step(info["teacher_action"])
            if terminated or truncated:
                break
        got = with_goal.goal[with_goal.episode == index]
        np.testing.assert_array_equal(got, np.asarray(want, np.float32))
        heading = ~np.isnan(got[:, 0])
        assert heading.any() and (~heading).any() and (got[heading, 2] > 0).any()  # some out of view


def test_the_end_to_end_bench_measures_both_sides(capsys: pytest.CaptureFixture[str]) -> None:
    assert agent_main(["bench", "--rounds", "4", "--agents", "2", "--seconds", "0.3", "--backend", "torch"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["evaluation_frames_per_s"] > 0 and result["cnn_in_process_frames_per_s"] > 0
    ratio = result["evaluation_frames_per_s"] / result["cnn_in_process_frames_per_s"]
    assert result["ratio"] == pytest.approx(ratio, rel=0.02, abs=0.01)
    assert result["backend"] == "torch:" + result["cnn_precision"] and result["ticks"] > 0
    shares = result["tick_share"]  # where the run's wall time went: the parts add up to it
    assert set(shares) == {"cnn", "predict_protocol", "step_many", "reset_many", "agent"}
    assert sum(shares.values()) == pytest.approx(1.0, abs=0.01) and shares["cnn"] > 0
