"""CSV and PNG outputs: curves (Figures 8 and 9 of the paper) and trajectory sheets."""

from __future__ import annotations

import contextlib
import csv
import os
import sys
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np


def write_csv(path: str, rows: Sequence[dict[str, Any]]) -> None:
    """Rows of dicts to CSV (columns: every row's keys, in the order first seen; a row without one leaves it
    empty)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(dict.fromkeys(k for row in rows for k in row)), restval="")
        writer.writeheader()
        writer.writerows(rows)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_lines(
    path: str,
    x: Sequence[float],
    series: dict[str, Sequence[float]],
    xlabel: str,
    ylabel: str,
    title: str,
    *,
    bands: dict[str, tuple[Sequence[float], Sequence[float]]] | None = None,
    xs: dict[str, Sequence[float]] | None = None,
    levels: dict[str, float] | None = None,
) -> None:
    """A PNG line plot of one or more series. `bands[name]` shades (low, high) around a series, `xs[name]`
    gives a series its own x values, `levels[name]` draws a dashed horizontal reference line."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
    for label, ys in series.items():
        sx = list((xs or {}).get(label, x))
        (line,) = ax.plot(sx, ys, marker="o", label=label)
        if bands and label in bands:
            low, high = bands[label]
            ax.fill_between(sx, low, high, color=line.get_color(), alpha=0.18, linewidth=0)
    for k, (label, y) in enumerate((levels or {}).items()):
        ax.axhline(y, linestyle=("--", ":", "-.")[k % 3], color=("0.35", "0.55", "0.2")[k % 3], label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_bars(
    path: str,
    groups: Sequence[str],
    series: dict[str, Sequence[float | None]],
    ylabel: str,
    title: str,
    *,
    errors: dict[str, tuple[Sequence[float], Sequence[float]]] | None = None,
) -> None:
    """Grouped bars (one group per entry of `groups`, one bar per series; None leaves a gap); `errors[name]`
    gives (low, high) whiskers. More than 8 groups lie as rows of horizontal bars, the first on top, the figure
    as tall as they need, so that every group's label stays readable."""
    plt = _pyplot()
    horizontal = len(groups) > 8
    size = (9.0, 1.6 + 0.42 * len(groups)) if horizontal else (6.4, 4.2)
    fig, ax = plt.subplots(figsize=size, dpi=100)
    width = 0.8 / max(len(series), 1)
    for k, (label, values) in enumerate(series.items()):
        at = [g + (k - (len(series) - 1) / 2) * width for g in range(len(groups))]
        lengths = [float("nan") if v is None else v for v in values]
        whiskers = None
        if errors and label in errors:
            low, high = errors[label]
            whiskers = [[h - lo for h, lo in zip(lengths, low, strict=True)],
                        [hi - h for h, hi in zip(lengths, high, strict=True)]]  # fmt: skip
        if horizontal:
            ax.barh(at, lengths, width, label=label, xerr=whiskers, capsize=2)
        else:
            ax.bar(at, lengths, width, label=label, yerr=whiskers, capsize=3)
    if horizontal:
        ax.set_yticks(range(len(groups)), groups, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel(ylabel)
        ax.grid(alpha=0.3, axis="x")
        fig.suptitle(title)  # over the whole figure: the labels leave the axes too narrow for it
    else:
        ax.set_xticks(range(len(groups)), groups)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
        ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def tile(images: Sequence[np.ndarray], columns: int = 4, pad: int = 4) -> np.ndarray:
    """Images (any sizes) in a grid on a dark background."""
    h = max(i.shape[0] for i in images)
    w = max(i.shape[1] for i in images)
    rows = (len(images) + columns - 1) // columns
    sheet = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, 3), 20, dtype=np.uint8)
    for k, image in enumerate(images):
        r, c = divmod(k, columns)
        y, x = pad + r * (h + pad), pad + c * (w + pad)
        sheet[y : y + image.shape[0], x : x + image.shape[1]] = image
    return sheet


def save_png(path: str, rgb: np.ndarray) -> None:
    """Write an RGB image as PNG."""
    import cv2

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    cv2.imwrite(path, cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))


@contextlib.contextmanager
def _stderr_silenced() -> Iterator[None]:
    """File descriptor 2 points at /dev/null for the duration (C libraries write there directly)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


CODECS = {".webm": "VP80", ".mp4": "mp4v"}  # VP8 WebM plays in browsers; OpenCV's MP4 (MPEG-4 part 2) does not


def write_video(path: str, frames: Sequence[np.ndarray], fps: int = 20) -> None:
    """RGB frames (all the same size, even width and height) to a video file: `.webm` (VP8) or `.mp4`."""
    import cv2

    ext = os.path.splitext(path)[1].lower()
    if ext not in CODECS:
        raise ValueError(f"video {path}: the name must end in {' or '.join(CODECS)}")
    h, w = frames[0].shape[:2]
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with _stderr_silenced():  # FFmpeg's WebM muxer knows no codec tags and says so once per file, harmlessly
        writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*CODECS[ext]), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"cannot write video {path}")
    for frame in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
    writer.release()


def side_by_side(first_person: np.ndarray, top: np.ndarray, height: int = 240) -> np.ndarray:
    """The first-person frame and the top-down view, scaled to one height, side by side."""
    import cv2

    def fit(image: np.ndarray) -> np.ndarray:
        scale = height / image.shape[0]
        size = (int(round(image.shape[1] * scale)), height)
        return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST)

    gap = np.full((height, 6, 3), 20, dtype=np.uint8)
    out = np.concatenate([fit(first_person), gap, fit(top)], axis=1)
    return out[:, : out.shape[1] - out.shape[1] % 2]  # even width for video codecs
