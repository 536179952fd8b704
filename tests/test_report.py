"""What a person sees: annotated pictures, captioned trajectory panels, TensorBoard scalars without torch,
report pages, and the demo's page in a real headless browser."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent_client.cli import main as agent_main
from agent_client.evaluate import RoundRecord
from agent_client.report import Report, markdown_to_html
from agent_client.watch import (
    GREEN,
    HEIGHT,
    PANEL_WIDTH,
    RED,
    WIDTH,
    Step,
    compose,
    label_panel,
    outcome_of,
    panel,
    pick_seeds,
)
from protocol.tbevents import crc32c, write_scalars

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


def step(entropy: float, outcome: str | None = None, success: bool | None = None) -> Step:
    probs = {"turn_left": 0.2, "turn_right": 0.1, "forward": 0.7}
    return Step(seed=7, frame=3, time_limit=450, probs=probs, entropy=entropy, beta=0.5, action="forward",
                teacher_action="turn_left", outcome=outcome, success=success)  # fmt: skip


def share(image: np.ndarray, color: tuple[int, int, int]) -> float:
    return float(np.all(image == np.array(color, dtype=np.uint8), axis=-1).mean())


def test_an_annotated_picture_has_its_three_columns_and_shows_entropy_against_beta() -> None:
    first_person = np.full((90, 120, 3), 200, dtype=np.uint8)
    top = np.full((240, 240, 3), 90, dtype=np.uint8)
    picture = compose(first_person, top, step(0.2))
    assert picture.shape == (HEIGHT, WIDTH, 3) and WIDTH % 2 == 0 and HEIGHT % 2 == 0
    assert (picture[:, :320] == 200).all()  # the network's input, scaled by nearest neighbours
    assert (picture[:, 326:566] == 90).all()  # the top view
    sure, unsure = panel(step(0.2)), panel(step(0.9))
    assert sure.shape == (HEIGHT, PANEL_WIDTH, 3)
    assert share(sure, GREEN) > 0 and share(sure, RED) < share(unsure, RED)  # red only beyond beta
    assert not (panel(step(0.2)) == panel(step(0.21))).all()  # the bar follows the entropy
    banner = panel(step(0.2, "FAILURE: time limit", False))[HEIGHT - 40 :]
    assert share(banner, RED) > 0.5
    assert share(panel(step(0.2, "SUCCESS", True))[HEIGHT - 40 :], GREEN) > 0.5


def test_trajectory_panels_are_captioned_and_failures_framed_red() -> None:
    top = np.full((200, 200, 3), 90, dtype=np.uint8)
    failed = label_panel(top, 12, False, 450, 3)
    won = label_panel(top, 13, True, 80, 0)
    assert failed.shape == won.shape == (238, 200, 3)
    assert (failed[0, :] == RED).all() and (failed[:, 0] == RED).all()
    assert not (won[0, :] == RED).all()
    assert (won[200:] != failed[200:]).any()  # different captions


def test_the_watched_rounds_include_the_first_failure() -> None:
    def rec(seed: int, success: bool) -> RoundRecord:
        return RoundRecord(seed - 100, seed, success, 10, 0, 0, None, None, None)

    records = [rec(105, True), rec(101, True), rec(104, False), rec(102, True), rec(106, False)]
    assert pick_seeds(records, 3) == [101, 102, 104]
    assert pick_seeds([r for r in records if r.success], 2) == [101, 102]
    assert pick_seeds(records, 10) == [101, 102, 104, 105, 106]


def test_outcomes_say_why_a_round_failed() -> None:
    assert outcome_of("reach_flag", {"success": True, "events": ["reached_flag"]}, False) == ("SUCCESS", True)
    assert outcome_of("reach_flag", {"success": False, "events": []}, True) == ("FAILURE: time limit", False)
    wrong = {"success": False, "events": ["collision", "reached_ball"]}
    assert outcome_of("reach_correct_object", wrong, False) == ("FAILURE: reached ball", False)
    assert outcome_of("eat_disks", {"success": False, "score": 4}, True) == ("ate 4 disks", None)


def test_scalar_event_files_are_read_back_by_tensorboard(tmp_path: Path) -> None:
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    for i in range(3):
        write_scalars(str(tmp_path), f"{i:04d}", i, {"active/success_rate": 0.5 + i / 10, "active/labels": 500 + i,
                                                     "active/query_rate": None if i == 0 else 0.25})  # fmt: skip
    write_scalars(str(tmp_path), "0002", 2, {"active/success_rate": 0.7, "active/labels": 502})  # re-made: replaced
    assert len(os.listdir(tmp_path)) == 3
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert [(e.step, round(e.value, 4)) for e in events.Scalars("active/success_rate")] == [(0, 0.5), (1, 0.6),
                                                                                           (2, 0.7)]  # fmt: skip
    assert [e.step for e in events.Scalars("active/query_rate")] == [1]  # None is left out


def test_the_agents_scalar_writer_does_not_import_torch() -> None:
    code = "import sys, protocol.tbevents, agent_client.report, agent_client.watch; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_a_report_links_its_files_relatively_and_refuses_a_missing_one(tmp_path: Path) -> None:
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "a.png").write_bytes(b"x")
    page = Report("A <run>").table([{"k": "<b>", "v": 0.123456}]).image(str(tmp_path / "plots" / "a.png"), "a plot")
    text = Path(page.write(str(tmp_path / "report.html"))).read_text()
    assert 'src="plots/a.png"' in text and "&lt;b&gt;" in text and "0.1235" in text and "A &lt;run&gt;" in text
    with pytest.raises(ValueError, match="does not exist"):
        Report("x").image(str(tmp_path / "missing.png"), "gone").write(str(tmp_path / "r2.html"))
    html = markdown_to_html("# Table 2\n\n| a | b |\n|---|---|\n| 1 | `x` |\n\nsome **text**\n- one\n- two\n")
    assert "<h2>Table 2</h2>" in html and "<td>1</td><td><code>x</code></td>" in html
    assert "<b>text</b>" in html and "<li>two</li>" in html and "---" not in html


def browse(page: Path) -> tuple[str, str]:
    """The page's DOM after its scripts ran, in headless Chromium, and what the browser logged."""
    assert CHROMIUM is not None
    run = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr", "--v=0",
                          "--virtual-time-budget=10000", "--dump-dom", page.resolve().as_uri()],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    return run.stdout, run.stderr


@pytest.mark.timeout(240)
def test_the_demo_page_shows_its_video_and_pictures_in_a_browser(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "demo"
    assert agent_main(["demo", "--rounds", "4", "--agents", "2", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["report"] == str(out / "report.html") and len(result["watched"]) == 3
    import cv2

    video = cv2.VideoCapture(str(out / "demo.webm"))
    ok, first = video.read()
    assert ok and first.shape == (HEIGHT, WIDTH, 3)
    count = 1 + sum(1 for _ in iter(lambda: video.read()[0], False))
    watched = result["watched"]
    assert count == sum(row["frames"] + 20 for row in watched)  # each frame acted on, then the last held 1 s
    sheet = cv2.imread(str(out / "trajectories.png"))
    assert sheet is not None and sheet.shape[0] > 200
    text = (out / "report.html").read_text()
    for name in ("demo.webm", "demo.mp4", "trajectories.png", "rounds.jsonl"):
        assert f'"{name}"' in text and (out / name).exists()
    assert text.index("demo.webm") < text.index("demo.mp4")  # the source browsers play comes first
    if CHROMIUM is None:
        pytest.skip("no chromium here: the page's files were checked, not its rendering")
    dom, log = browse(out / "report.html")
    assert 'data-media="ok"' in dom, log[-2000:]
    assert "Uncaught" not in log
    # the check can fail: OpenCV's MP4 alone does not play in Chromium, and a missing image is named
    Report("mp4 only").video([str(out / "demo.mp4")], "mp4v").write(str(out / "mp4.html"))
    shutil.copy(out / "trajectories.png", out / "gone.png")
    Report("gone").image(str(out / "gone.png"), "soon gone").write(str(out / "gone.html"))
    (out / "gone.png").unlink()
    for name in ("mp4.html", "gone.html"):
        dom, log = browse(out / name)
        assert 'data-media="broken"' in dom and "Missing or unplayable" in dom
        assert "report: cannot show" in log
