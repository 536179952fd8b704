"""`activenav-research`: the paper's experiments and the research tools, one command each."""

from __future__ import annotations

import argparse
import os
import sys

from protocol.cli import add_json_flag, emit, program_parser, run_command


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `activenav-research`."""
    from activenav_research.reproduce import EXPERIMENTS, SCALES
    from activenav_research.shadow import TEACHER_PHASES
    from agent_client.cli import evaluate_options
    from simulator_server.tasks import TASKS
    from simulator_server.teacher import TEACHER_MODES

    parser = program_parser("activenav-research", "ActiveNav's research wing: the paper's experiments and the "
                            "tools that investigate the simulator and its teachers.")  # fmt: skip
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("reproduce", help="the paper's tables and figures, one command each (resumable)")
    r.add_argument("experiment", choices=[*EXPERIMENTS, "all"], help="what to reproduce (all: every one, in order)")
    r.add_argument("--scale", choices=sorted(SCALES), default="paper",
                   help="paper: the paper's protocol; quick: every step end to end in small numbers")  # fmt: skip
    r.add_argument("--out", default=None, help="workspace directory shared by the experiments "
                   "(default runs/reproduce-SCALE)")  # fmt: skip
    r.add_argument("--resume", action="store_true", help="continue the workspace: only what is missing runs")
    r.add_argument("--ray", metavar="auto|ADDRESS|local", help="run the servers and the collections' and "
                   "evaluations' agents on a Ray cluster (the workspace on a filesystem all nodes mount)")  # fmt: skip
    r.add_argument("--report", action="store_true",
                   help="run nothing: write the outputs from the finished steps (fig8: its finished runs)")  # fmt: skip
    r.add_argument("--export", metavar="DIR", help="then copy the workspace without its data sets and models to DIR "
                   "(small enough to commit; a copy resumes with --out DIR --resume)")  # fmt: skip
    add_json_flag(r)

    abl = sub.add_parser(
        "teacher-ablations",
        help="the memory teacher with chosen flaws (other search luck, slips, a short memory, worse eyes, an "
        "oracle's knowledge) on seeded rounds, each against the flawless teacher on the same seeds",
    )
    abl.add_argument("--task", default="eat_disks", choices=sorted(TASKS), help="the task")
    abl.add_argument("--rounds", type=int, default=1000, help="rounds per variant")
    abl.add_argument("--seed", "--first-seed", dest="seed", type=int, default=1_000_000,
                     help="round r plays seed SEED + r (1000000: the evaluations' rounds)")  # fmt: skip
    abl.add_argument("--variants", default=None,
                     help="comma-separated flaws, each search:K, slip:E, forget:K, rows:N, oracle, joined by + "
                     "(default: a sweep of each)")  # fmt: skip
    abl.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    abl.add_argument("--out", default=None, help="append every round to this JSON-lines file")
    abl.add_argument("--resume", action="store_true", help="continue --out, playing only the rounds it lacks")
    abl.add_argument("--png", default=None, help="draw each variant's score ratio and interval to this PNG")
    abl.add_argument("--agreement", action="store_true",
                     help="the flawless teacher shadows each round: how often the variant took its action "
                     "(about twice the time)")  # fmt: skip
    add_json_flag(abl)

    ev = sub.add_parser(
        "evaluate",
        help="agent-client evaluate with the analyses: the teacher shadowing the "
        "network's frames, acting in chosen phases of its own, or replayed from an earlier file",
    )
    evaluate_options(ev)
    g = ev.add_argument_group("analysis")
    g.add_argument("--shadow", action="store_true",
                   help="the teacher also labels the network's own frames (never acting there): how often the "
                   "network acts as the teacher would, while it heads for a target and while it searches; and "
                   "where each side's frames went (searching, heading for a target in view or out of it) and "
                   "when each point came, the network's rounds against the teacher's")  # fmt: skip
    g.add_argument("--teacher-acts", metavar="PHASES", default="",
                   help="comma-separated phases of the teacher (" + ", ".join(TEACHER_PHASES) + ") in which the "
                   "teacher acts in the network's rounds instead of the network (implies --shadow): what the "
                   "network would score if it played as the teacher there; in_view is in_view_turn (where the "
                   "teacher turns) and in_view_forward together, in_view_turn is in_view_turn_small (its target "
                   "under 10 degrees off the heading) and in_view_turn_wide together, and in_view_turn_onset "
                   "is the first frame of each of its turns in view")  # fmt: skip
    g.add_argument("--teacher-from", metavar="JSONL",
                   help="take the teacher's rounds from an earlier evaluation's per-round file of these seeds "
                   "(same task, world, time limit and teacher) instead of playing them again (about half the "
                   "simulator's frames); the teacher still plays the first --agents rounds, which must match the "
                   "file")  # fmt: skip
    add_json_flag(ev)

    ensemble = sub.add_parser("ensemble", help="one model of several recurrent models on one frozen encoder, "
                              "acting by their average policy (nothing is trained)")  # fmt: skip
    ensemble.add_argument("models", nargs="+", metavar="MODEL", help="two or more model files of one recurrent "
                          "network, trained on the same frozen encoder (train --init M --encoder-only)")  # fmt: skip
    ensemble.add_argument("--out", required=True, help="model file to write (network NAME_ensemble: serve it with "
                          "--import activenav_research.networks)")  # fmt: skip
    ensemble.add_argument("--weights-dtype", choices=["float32", "float16", "bfloat16"], default="float32",
                          help="dtype of the saved weights (default float32: each member's own)")  # fmt: skip
    add_json_flag(ensemble)

    vis = sub.add_parser("visibility", help="fraction of teacher frames in which the task's floor marks show")
    vis.add_argument("--rounds", type=int, default=1000, help="rounds per task and teacher")
    vis.add_argument("--seed", "--first-seed", dest="seed", type=int, default=0, help="round r plays seed SEED + r")
    vis.add_argument("--tasks", default="follow_line,eat_disks", help="comma-separated tasks with floor marks")
    vis.add_argument("--modes", default="memory", help=f"comma-separated teacher modes, of {', '.join(TEACHER_MODES)}")
    vis.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes")
    add_json_flag(vis)
    return parser


def _reproduce(args: argparse.Namespace) -> int:
    from activenav_research.reproduce import EXPERIMENTS, export_workspace, reproduce

    experiments = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    out = args.out or os.path.join("runs", f"reproduce-{args.scale}")
    results = reproduce(experiments, scale=args.scale, out=out, resume=args.resume, report_only=args.report,
                        ray=args.ray)  # fmt: skip
    for name, result in results.items():
        print(f"{name}: {result['outputs']}/{name}.md ({result['wall_s'] / 60:.1f} min of steps; "
              f"{result['this_run_s']:.0f} s this run)")  # fmt: skip
    summary: dict = {name: {k: r[k] for k in ("outputs", "wall_s", "this_run_s")} for name, r in results.items()}
    if args.export:
        files = export_workspace(out, args.export)
        print(f"exported {len(files)} files to {args.export}")
        summary["exported"] = {"to": args.export, "files": len(files)}
    emit(summary, args.json)
    return 0


def _teacher_ablations(args: argparse.Namespace) -> int:
    from activenav_research.teacher_ablations import DEFAULT_VARIANTS, markdown, plot, run

    variants = (args.variants or DEFAULT_VARIANTS).split(",")
    summary = run(args.task, variants, rounds=args.rounds, first_seed=args.seed, workers=args.workers,
                  out=args.out, resume=args.resume, agreement=args.agreement)  # fmt: skip
    print(markdown(summary), flush=True)
    if args.png:
        plot(summary, args.png)
    emit(summary, args.json)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from functools import partial

    from activenav_research.shadow import evaluate_with_analysis
    from agent_client.cli import evaluate_command
    from agent_client.launcher import importing

    acts = frozenset(p for p in args.teacher_acts.split(",") if p)
    play = partial(evaluate_with_analysis, shadow=args.shadow, teacher_from=args.teacher_from, teacher_acts=acts)
    with importing([*(args.imports or []), "activenav_research.networks"]):  # the wing's networks, served here
        summary = evaluate_command(args, play)
    if "shadow" in summary:
        print_shadow(summary)
    emit(summary, args.json)
    return 0


def print_shadow(s: dict) -> None:
    """The shadow's lines of an evaluation summary (`evaluate(shadow=True)`)."""
    sh = s["shadow"]
    parts = [f"the teacher's action in {sh['agreement'] * 100:.1f}% of its {sh['frames']} frames"]
    for key, what in (("agreement_heading", "heading for a target"), ("agreement_searching", "searching")):
        if sh[key] is not None:
            parts.append(f"{sh[key] * 100:.1f}% while the teacher was {what}")
    print(f"shadow: the network took {'; '.join(parts)} (searching: {sh['search_fraction'] * 100:.1f}% of frames)")
    if "teacher_acted" in sh:
        print(f"  the teacher acted instead ({s['teacher_acts']}) in {sh['teacher_acted'] * 100:.1f}% of frames")
    for phase, kinds in sh["disagreements"].items():
        top = ", ".join(f"{k} {v * 100:.1f}%" for k, v in list(kinds.items())[:4])
        print(f"  disagreements while {phase} (teacher>network, of those frames): {top}")
    if sh.get("by_view"):
        print("  heading, by the teacher's target in view or frames unseen (share of heading frames, agreement, "
              "share of the heading disagreements):")  # fmt: skip
        for row in sh["by_view"]:
            print(f"    {row['view']:<14} {row['share'] * 100:5.1f}%  {row['agreement'] * 100:5.1f}%  "
                  f"{row['of_disagreements'] * 100:5.1f}%")  # fmt: skip
    if sh.get("by_goal"):
        print("  heading, by the teacher's target (distance, in view or frames unseen: share of heading frames, "
              "agreement):")  # fmt: skip
        for row in sh["by_goal"]:
            share, agree = row["share"] * 100, row["agreement"] * 100
            print(f"    {row['distance_m']:>4} m, {row['view']:<14} {share:5.1f}%  {agree:5.1f}%")
    if sh.get("time_by_phase"):
        print("  frames per round, network / teacher on the same seeds, by the teacher's score (searching, "
              "heading in view, heading out of view; median frames to each point):")  # fmt: skip
        for row in sh["time_by_phase"]:
            net, ref = row["net"], row["teacher"]
            cells = "  ".join(f"{net[k]:5.1f} / {ref[k]:5.1f}" for k in ("searching", "in_view", "unseen"))
            gaps = " / ".join("-" if g is None else f"{g:g}" for g in (net["median_gap"], ref["median_gap"]))
            print(f"    {row['teacher_score_bin']:>4}: {row['rounds']:4d} rounds, score {net['score']} / "
                  f"{ref['score']}  {cells}  gap {gaps}")  # fmt: skip


def _ensemble(args: argparse.Namespace) -> int:
    from activenav_research.ensemble import ensemble_models

    summary = ensemble_models(args.models, args.out, args.weights_dtype)
    print(f"{args.out}: {summary['network']} of {summary['heads']} members, version {summary['version']}, "
          f"{summary['bytes'] / 1e6:.1f} MB")  # fmt: skip
    emit(summary, args.json)
    return 0


def _visibility(args: argparse.Namespace) -> int:
    from activenav_research.visibility import measure_visibility
    from simulator_server.cli import names
    from simulator_server.tasks import TASKS
    from simulator_server.teacher import TEACHER_MODES

    results = []
    for task in names(args.tasks, TASKS, "task"):
        for mode in names(args.modes, TEACHER_MODES, "teacher mode"):
            r = measure_visibility(task, mode, args.rounds, args.seed, args.workers)
            results.append(r)
            print(f"{task:22s} {mode:7s} marks in view in {r['fraction'] * 100:6.2f}% of {r['frames']} teacher frames"
                  f"  (worst round: seed {r['worst_round']['seed']}, {r['worst_round']['fraction'] * 100:.1f}%)",
                  flush=True)  # fmt: skip
    emit({"results": results}, args.json)
    return 0


COMMANDS = {"reproduce": _reproduce, "evaluate": _evaluate, "ensemble": _ensemble,
            "teacher-ablations": _teacher_ablations, "visibility": _visibility}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point: a user error is one line on stderr and exit code 1 (`protocol.cli`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from prediction_server.modelfile import ModelFileError
    from protocol.dataset import DatasetError

    return run_command("activenav-research", args.command, lambda: COMMANDS[args.command](args),
                       errors=(DatasetError, ModelFileError))  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
