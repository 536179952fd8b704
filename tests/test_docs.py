"""The user documents stay short and lead with what a newcomer needs."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_is_short_and_starts_with_the_two_commands() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.split()) <= 1200
    head = text.splitlines()[:40]
    assert "pip install torch==2.13.0 -e . && agent-client demo" in head
    assert 'pip install torch==2.13.0 -e ".[dev]" && python -m pytest -q' in head


def test_results_and_benchmarks_open_with_their_summary() -> None:
    for name in ("RESULTS.md", "BENCHMARKS.md"):
        first_screen = (ROOT / name).read_text().splitlines()[:60]
        assert any(line.startswith("| task") or line.startswith("| what") for line in first_screen), name
        assert any(line.startswith("Contents:") for line in first_screen), name


def test_every_docs_page_the_readme_links_exists() -> None:
    text = (ROOT / "README.md").read_text()
    pages = ("docs/tasks.md", "docs/networks.md", "docs/recipes.md", "docs/experiments.md", "docs/tools.md",
             "docs/deployment.md", "docs/strategies.md", "docs/backends.md", "LICENSE", "CITATION.cff")  # fmt: skip
    for page in pages:
        assert page in text and (ROOT / page).exists(), page
