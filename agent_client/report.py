"""`report.html`: one static page per run (demo, watch, evaluate, active, reproduce).

The page is self-contained apart from the run's own files beside it (images, videos, CSV), which it links by
relative paths, so the directory can be moved or archived whole. No server, no network fetches: it opens from
disk. A small inline script checks every image and video once the page has loaded; a file that is missing or
will not decode is listed in a red line at the top and logged with `console.error`, and `<body
data-media="ok|broken">` says which (the headless-browser test reads it).
"""

from __future__ import annotations

import datetime
import html
import os
import re
from collections.abc import Iterable, Sequence
from typing import Any

from protocol.atomicfile import atomic_write

STYLE = """
body{font:15px/1.45 system-ui,sans-serif;margin:2em auto;max-width:1100px;padding:0 1em;color:#222}
h1{font-size:1.6em;margin-bottom:.2em} h2{margin-top:1.6em;border-bottom:1px solid #ddd}
.sub{color:#666;margin-top:0} table{border-collapse:collapse;margin:.6em 0}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top} th{background:#f3f3f3}
figure{margin:1em 0} figcaption{color:#555;font-size:.92em} img,video{max-width:100%;border:1px solid #ccc}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto} #media-problems{color:#b00;font-weight:bold}
"""

# Once everything has loaded: every <img> decoded, every <video> with its first frame (or an error).
CHECK = """
(function(){
  const problems=[];
  const imgs=[...document.images].map(i=>new Promise(r=>{
    const done=()=>{if(!i.naturalWidth)problems.push(i.getAttribute('src'));r();};
    i.complete?done():(i.onload=done,i.onerror=done);}));
  const vids=[...document.querySelectorAll('video')].map(v=>new Promise(r=>{
    if(v.readyState>=2)return r();
    v.addEventListener('loadeddata',()=>r(),{once:true});
    v.addEventListener('error',()=>{problems.push(v.currentSrc||'video');r();},true);
    const s=v.querySelectorAll('source');if(s.length)s[s.length-1].addEventListener('error',()=>{
      problems.push('video: no source plays ('+[...s].map(x=>x.getAttribute('src')).join(', ')+')');r();});
    v.load();}));
  Promise.all([...imgs,...vids]).then(()=>{
    document.body.dataset.media=problems.length?'broken':'ok';
    if(problems.length){
      document.getElementById('media-problems').textContent='Missing or unplayable: '+problems.join('; ');
      problems.forEach(p=>console.error('report: cannot show '+p));}
  });
})();
"""

VIDEO_TYPES = {".webm": "video/webm", ".mp4": "video/mp4"}


def percent(x: float | None, ci: Sequence[float] | None = None) -> str:
    """`95.8 %`, with its interval `95.8 % (94.4–96.9)` when given; a dash for None."""
    if x is None or x == "":
        return "—"
    text = f"{100 * float(x):.1f} %"
    if ci:
        text += f" ({100 * ci[0]:.1f}–{100 * ci[1]:.1f})"
    return text


def evaluation_rows(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """An `evaluate` summary as (measure, value) rows."""
    rows = [("task", summary["task"]), ("rounds", summary["rounds"]), ("time limit (frames)", summary["time_limit"])]
    rows += [("policy (network output to action)", summary.get("policy", "argmax"))]
    if "success_rate" in summary:
        rows += [
            ("success, network (95 % CI)", percent(summary["success_rate"], summary["success_ci95"])),
            ("success, teacher on the same seeds", percent(summary.get("teacher_success_rate"))),
            ("mean frames to success", _number(summary.get("mean_frames_to_success"))),
        ]
    else:
        rows += [
            ("disks eaten, network", summary["disks_eaten"]),
            ("disks per round", _number(summary["disks_per_round"], 2)),
            ("disks eaten, teacher on the same seeds", summary.get("teacher_disks_eaten", "—")),
        ]
    rows += [("collisions per round", _number(summary["collisions_per_round"], 2))]
    if summary.get("frames_per_s"):
        rows += [("simulator frames/s (both players, whole loop)", _number(summary["frames_per_s"]))]
    return [{"measure": k, "value": v} for k, v in rows]


def model_rows(info: dict[str, Any]) -> list[dict[str, Any]]:
    """A model's metadata (the predictor's `model_info` or a file's) as (field, value) rows."""
    training = info.get("training") or {}
    rows = [
        ("model", info.get("name", "—")),
        ("version", info.get("version", "—")),
        ("network", info.get("network", "—")),
        ("world", info.get("world", "—")),
        ("trained on (samples)", training.get("samples", "—")),
        ("best epoch", training.get("best_epoch", "—")),
        ("validation error", percent(training.get("val_error"))),
        ("test error", percent(training.get("test_error"))),
        ("training command", training.get("command", "—")),
    ]
    return [{"field": k, "value": v} for k, v in rows]


def evaluation_page(path: str, summary: dict[str, Any], model: dict[str, Any], command: str, rounds_file: str,
                    curve: str | None = None) -> str:  # fmt: skip
    """The page of an `evaluate` run (beside its rounds file): the summary, the time-limit curve if one was
    drawn, the model and the command."""
    report = Report(f"ActiveNav evaluation: {summary['task']}",
                    f"model {model.get('name')} (version {model.get('version')})")  # fmt: skip
    report.heading("Summary").table(evaluation_rows(summary))
    if curve:
        report.image(curve, "success against the fraction of the time limit, read off the same rounds")
    report.link(rounds_file, "every round, as JSON lines")
    report.heading("Model").table(model_rows(model))
    report.heading("Command").code([command])
    return report.write(path)


def _number(x: float | None, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


class Report:
    """A page built top to bottom; `write(path)` resolves every linked file relative to the page."""

    def __init__(self, title: str, subtitle: str | None = None) -> None:
        self.title = title
        self.parts: list[Any] = []  # HTML strings, or (kind, file(s), caption) resolved at write time
        self.files: list[str] = []  # absolute paths of linked files, checked at write time
        stamp = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
        self.subtitle = f"{subtitle} · written {stamp}" if subtitle else f"written {stamp}"

    def heading(self, text: str) -> Report:
        self.parts.append(f"<h2>{html.escape(text)}</h2>")
        return self

    def paragraph(self, text: str) -> Report:
        self.parts.append(f"<p>{html.escape(text)}</p>")
        return self

    def table(self, rows: Sequence[dict[str, Any]], columns: dict[str, str] | None = None) -> Report:
        """Rows of dicts; `columns` maps keys to headers (default: the first row's keys)."""
        if not rows:
            return self.paragraph("(no rows yet)")
        columns = columns or {k: k for k in rows[0]}
        head = "".join(f"<th>{html.escape(h)}</th>" for h in columns.values())
        body = "".join(
            "<tr>" + "".join(f"<td>{html.escape(_cell(row.get(k, '')))}</td>" for k in columns) + "</tr>"
            for row in rows
        )
        self.parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        return self

    def image(self, path: str, caption: str) -> Report:
        self.parts.append(("img", os.path.abspath(path), caption))
        return self

    def video(self, paths: Sequence[str], caption: str) -> Report:
        """A video element with one source per file, in order (put the WebM first: browsers play VP8)."""
        self.parts.append(("video", [os.path.abspath(p) for p in paths], caption))
        return self

    def link(self, path: str, text: str) -> Report:
        self.parts.append(("link", os.path.abspath(path), text))
        return self

    def code(self, lines: Iterable[str]) -> Report:
        self.parts.append("<pre>" + html.escape("\n".join(lines)) + "</pre>")
        return self

    def markdown(self, text: str) -> Report:
        """The project's own markdown (headings, pipe tables, bullet lists, paragraphs; `code` and **bold**)."""
        self.parts.append(markdown_to_html(text))
        return self

    def write(self, path: str) -> str:
        """Write the page atomically to `path`; a linked file that does not exist is a `ValueError`."""
        base = os.path.dirname(os.path.abspath(path))
        body = []
        for part in self.parts:
            if isinstance(part, str):
                body.append(part)
                continue
            kind, target, caption = part
            targets = target if isinstance(target, list) else [target]
            missing = [t for t in targets if not os.path.exists(t)]
            if missing:
                raise ValueError(f"report {path}: {missing[0]} does not exist")
            rel = [html.escape(os.path.relpath(t, base)) for t in targets]
            cap = html.escape(caption)
            if kind == "img":
                body.append(f'<figure><img src="{rel[0]}" alt="{cap}"><figcaption>{cap}</figcaption></figure>')
            elif kind == "video":
                sources = "".join(
                    f'<source src="{r}" type="{VIDEO_TYPES.get(os.path.splitext(r)[1], "video/webm")}">' for r in rel
                )
                links = ", ".join(f'<a href="{r}">{r}</a>' for r in rel)
                body.append(f"<figure><video controls loop muted preload=auto>{sources}</video>"
                            f"<figcaption>{cap} ({links})</figcaption></figure>")  # fmt: skip
            else:
                body.append(f'<p><a href="{rel[0]}">{cap}</a></p>')
        page = (
            f"<!doctype html>\n<html lang=en><head><meta charset=utf-8><title>{html.escape(self.title)}</title>"
            f"<meta name=viewport content='width=device-width,initial-scale=1'><style>{STYLE}</style></head>\n"
            f"<body data-media=pending><h1>{html.escape(self.title)}</h1><p class=sub>{html.escape(self.subtitle)}"
            f"</p><p id=media-problems></p>\n" + "\n".join(body) + f"\n<script>{CHECK}</script></body></html>\n"
        )
        atomic_write(path, page.encode())
        return path


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list | tuple):
        return ", ".join(_cell(v) for v in value)
    return str(value)


def _inline(text: str) -> str:
    text = html.escape(text)
    text = re.sub(r"`([^`]+)`", r"<code>\1</code>", text)
    return re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", text)


def markdown_to_html(text: str) -> str:
    """The subset of markdown the project writes (see `Report.markdown`) as HTML."""
    out: list[str] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].rstrip()
        if not line:
            i += 1
        elif line.startswith("#"):
            level = min(len(line) - len(line.lstrip("#")) + 1, 4)  # the page's h1 is its title
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
            i += 1
        elif line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            rows = [r for r in block if not all(set(c) <= set("-: ") for c in r)]
            head, *rest = rows
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr></thead><tbody>"
                       + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rest)
                       + "</tbody></table>")  # fmt: skip
        elif line.lstrip().startswith(("- ", "* ")):
            items = []
            while i < len(lines) and lines[i].lstrip().startswith(("- ", "* ")):
                items.append(f"<li>{_inline(lines[i].lstrip()[2:])}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
        else:
            para = []
            while i < len(lines) and lines[i].strip() and not lines[i].startswith(("#", "|", "- ", "* ")):
                para.append(lines[i].strip())
                i += 1
            out.append(f"<p>{_inline(' '.join(para))}</p>")
    return "\n".join(out)
