"""Paired comparison of evaluations on the same seeds: `agent-client compare BASE.jsonl OTHER.jsonl ...`.

Two networks evaluated on the same seeds (`evaluate --seed S --rounds N`) met the same rooms, so the
difference between them is best read round by round: the rounds one won and the other lost (McNemar's exact
test), and for a task with a score (eat_disks) the difference of their scores with a bootstrap interval over
the rounds, in points of the teacher's score where the teacher played. The files are `evaluate`'s per-round
JSON lines (`--out`); rounds are matched by seed, and files whose seeds differ are refused (`--common`: only
the seeds they share count, as the first 200 rounds of a 1,000-round evaluation against a 200-round one).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from agent_client.evaluate import RoundRecord, summarise
from agent_client.stats import mcnemar_p

RESAMPLES = 4000


def by_seed(records: list[RoundRecord], name: str) -> dict[int, RoundRecord]:
    """The rounds of one file by seed; a `ValueError` names a seed that occurs twice."""
    rounds: dict[int, RoundRecord] = {}
    for record in records:
        if record.seed in rounds:
            raise ValueError(f"{name} holds seed {record.seed} twice: not one evaluation's rounds")
        rounds[record.seed] = record
    return rounds


def paired(base: list[RoundRecord], other: list[RoundRecord], *, names: tuple[str, str] = ("base", "other"),
           resamples: int = RESAMPLES, seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """`other` against `base`, round by round (matched by seed; a `ValueError` if their seeds differ):

    - `won`, `lost`: rounds `other` succeeded in and `base` did not, and the reverse; `mcnemar_p`;
    - `score_diff_per_round` with `score_diff_ci95` (a percentile bootstrap over the rounds, resampled as
      pairs with a generator seeded by `seed`), `more` / `fewer`: rounds with a higher / lower score;
    - with the teacher's scores of every round (from either file; where both hold them they must be equal, as
      on one seed they are), the same difference in points of the teacher's score: `points_of_teacher` and
      `points_of_teacher_ci95`.
    """
    a, b = by_seed(base, names[0]), by_seed(other, names[1])
    if a.keys() != b.keys():
        only_a, only_b = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
        raise ValueError(f"{names[0]} and {names[1]} were not played on the same seeds: {len(only_a)} only in "
                         f"{names[0]} (first {only_a[:3]}), {len(only_b)} only in {names[1]} "
                         f"(first {only_b[:3]})")  # fmt: skip
    seeds = sorted(a)
    if not seeds:
        raise ValueError(f"{names[0]} holds no rounds")
    won = sum(b[s].success and not a[s].success for s in seeds)
    lost = sum(a[s].success and not b[s].success for s in seeds)
    x = np.array([a[s].score for s in seeds], np.float64)
    y = np.array([b[s].score for s in seeds], np.float64)
    picks = np.random.default_rng(seed).integers(0, len(seeds), size=(resamples, len(seeds)))
    diffs = (y[picks] - x[picks]).mean(axis=1)
    result: dict[str, Any] = {
        "rounds": len(seeds),
        "won": int(won),
        "lost": int(lost),
        "mcnemar_p": mcnemar_p(won, lost),
        "more": int((y > x).sum()),
        "fewer": int((y < x).sum()),
        "score_diff_per_round": float((y - x).mean()),
        "score_diff_ci95": [float(v) for v in np.percentile(diffs, [2.5, 97.5])],
        "points_of_teacher": None,
        "points_of_teacher_ci95": None,
    }
    if any(None not in (a[s].teacher_score, b[s].teacher_score) and a[s].teacher_score != b[s].teacher_score
           for s in seeds):  # fmt: skip
        raise ValueError(f"the teacher's scores of {names[0]} and {names[1]} differ on the same seeds: not the same "
                         "task, world or teacher")  # fmt: skip
    teacher = [b[s].teacher_score if a[s].teacher_score is None else a[s].teacher_score for s in seeds]
    if all(t is not None for t in teacher):
        t = np.array(teacher, np.float64)
        if t.sum() > 0:
            top, bottom = (y - x)[picks].sum(axis=1), t[picks].sum(axis=1)
            ratio = top[bottom > 0] / bottom[bottom > 0] * 100
            result["points_of_teacher"] = float((y - x).sum() / t.sum() * 100)
            result["points_of_teacher_ci95"] = [float(v) for v in np.percentile(ratio, [2.5, 97.5])]
    return result


def compare(files: dict[str, list[RoundRecord]], common: bool = False) -> dict[str, Any]:
    """Each file's own summary (`evaluate.summarise`'s, less the task and time limit, which the rounds do not
    record; with `zero_score_rounds`) and, for every file after the first, `paired` against the first. `files`
    maps a name to its rounds, the base first. The measure is the score where any round has one, else success.
    With `common` only the seeds every file holds count (`left_out`: how many rounds of each file did not);
    without it, files of other seeds are refused."""
    if len(files) < 2:
        raise ValueError("compare needs a base evaluation and at least one other")
    protocols = {name: {json.dumps(r.protocol, sort_keys=True) for r in records if r.protocol is not None}
                 for name, records in files.items()}  # fmt: skip
    seen = set().union(*protocols.values())
    if len(seen) > 1:
        named = ", ".join(f"{name}: {sorted(p)}" for name, p in protocols.items())
        raise ValueError(f"the evaluations were played under other protocols (task, time limit, teacher, world or "
                         f"metric): {named}")  # fmt: skip
    left_out = dict.fromkeys(files, 0)
    if common:
        shared = set.intersection(*(set(by_seed(records, name)) for name, records in files.items()))
        if not shared:
            raise ValueError(f"the evaluations {list(files)} share no seed")
        left_out = {name: sum(r.seed not in shared for r in records) for name, records in files.items()}
        files = {name: [r for r in records if r.seed in shared] for name, records in files.items()}
    names = list(files)
    base = files[names[0]]
    scored = any(r.score or r.teacher_score for records in files.values() for r in records)
    rows = []
    for name, records in files.items():
        summary = summarise(records, "", not scored, 0)
        del summary["task"], summary["time_limit"]
        summary["zero_score_rounds"] = sum(r.score == 0 for r in records) if scored else None
        row: dict[str, Any] = {"file": name, "summary": summary}
        if name != names[0]:
            row["paired"] = paired(base, records, names=(names[0], name))
        rows.append(row)
    return {"base": names[0], "measure": "score" if scored else "success", "rows": rows, "left_out": left_out}


def describe(result: dict[str, Any]) -> list[str]:
    """The comparison as lines of text, one per file (the base first)."""
    lines = []
    if any(result["left_out"].values()):
        kept = result["rows"][0]["summary"]["rounds"]
        lines.append(f"the {kept} seeds all files hold; left out: " + ", ".join(
            f"{n} rounds of {name}" for name, n in result["left_out"].items() if n))  # fmt: skip
    for row in result["rows"]:
        s, p = row["summary"], row.get("paired")
        if result["measure"] == "score":
            teacher = s.get("teacher_disks_eaten")
            share = f" ({s['disks_eaten'] / teacher * 100:.1f} % of the teacher's {teacher})" if teacher else ""
            text = f"{s['disks_eaten']} in {s['rounds']} rounds{share}, {s['zero_score_rounds']} with none"
        else:
            low, high = s["success_ci95"]
            text = f"success {s['success_rate'] * 100:.1f} % ({low * 100:.1f}-{high * 100:.1f} %)"
        text += f", collisions a round {s['collisions_per_round']:.2f}"
        if p is None:
            lines.append(f"{row['file']} (base): {text}")
            continue
        if result["measure"] == "score":
            if p["points_of_teacher"] is not None:
                low, high = p["points_of_teacher_ci95"]
                diff = f"{p['points_of_teacher']:+.1f} points of the teacher's ({low:+.1f} to {high:+.1f})"
            else:
                low, high = p["score_diff_ci95"]
                diff = f"{p['score_diff_per_round']:+.3f} a round ({low:+.3f} to {high:+.3f})"
            diff += f"; more in {p['more']} rounds, fewer in {p['fewer']}"
        else:
            diff = f"won {p['won']}, lost {p['lost']} rounds (McNemar p {p['mcnemar_p']:.3g})"
        lines.append(f"{row['file']}: {text}; against the base {diff}")
    return lines
