"""`agent-client`: collect, evaluate, active learning, the local launcher and the demo.

Every command that needs a server and is not given its address starts one locally (and stops it).
Failures (a wrong address, a server that is not ours, a protocol mismatch, a predictor that died) are one
clear line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from contextlib import ExitStack
from typing import Any

from agent_client.active import STRATEGIES, ActiveConfig
from agent_client.launcher import LaunchError, Stack
from agent_client.links import TIMEOUT_ENV
from agent_client.policy import ARGMAX, Policy
from agent_client.seeds import DEMO, EVAL, TRAIN
from protocol.cli import add_json_flag, command_line, emit, forward_moved, program_parser, run_command
from protocol.dataset import DatasetError


def _sims(value: str | None) -> list[str] | None:
    return [a.strip() for a in value.split(",") if a.strip()] if value else None


def _policy(value: str) -> Policy:
    try:
        return Policy.parse(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


SIM_ENV, PREDICTOR_ENV = "ACTIVENAV_SIM", "ACTIVENAV_PREDICTOR"


def connection_options(p: argparse.ArgumentParser, predictor: bool = True, model: bool = True) -> None:
    """The shared connection options, in one group (`--sim`, `--predictor`; `--timeout` is the program's), each
    also read from its environment variable; `--model` for a predictor started locally."""
    g = p.add_argument_group("connection (each also from its environment variable)")
    g.add_argument("--sim", default=os.environ.get(SIM_ENV) or None, metavar="HOST:PORT,...",
                   help=f"simulator address(es) (${SIM_ENV}; default: start one locally)")  # fmt: skip
    if predictor:
        g.add_argument("--predictor", default=os.environ.get(PREDICTOR_ENV) or None, metavar="HOST:PORT",
                       help=f"prediction server (${PREDICTOR_ENV}; default: start one on --model)")  # fmt: skip
    if model:
        p.add_argument("--model", help="model file for a locally started predictor (default: the task's shipped "
                       "models/TASK.safetensors)")  # fmt: skip


def evaluate_options(e: argparse.ArgumentParser) -> None:
    """`evaluate`'s options (the research wing's analysis evaluation adds its own to them)."""
    e.add_argument("--task", required=True, help="task name (the simulator lists its tasks)")
    e.add_argument("--rounds", type=int, default=100, help="rounds the network plays (and the teacher, same seeds)")
    e.add_argument("--seed", type=int, default=EVAL.start, help="round r plays seed SEED + r")
    e.add_argument("--agents", type=int, default=16,
                   help="rounds played at once, in lock-step as one vector per simulator (one batched prediction "
                   "a tick)")  # fmt: skip
    e.add_argument("--time-limit-fraction", type=float, default=1.0,
                   help="play each round for this fraction of the task's time limit")  # fmt: skip
    e.add_argument("--sweep", help="comma-separated fractions: write the success-vs-time-limit curve")
    e.add_argument("--teacher", choices=["memory", "visual"], default="memory",
                   help="the teacher that plays the same seeds for comparison")  # fmt: skip
    policy_option(e)
    e.add_argument("--out", default=None, help="per-round JSON lines (default runs/eval-TASK.jsonl)")
    e.add_argument("--resume", action="store_true", help="continue the rounds in --out")
    connection_options(e)


def policy_option(p: argparse.ArgumentParser) -> None:
    """`--policy`: how the network's output becomes an action."""
    p.add_argument("--policy", type=_policy, default=ARGMAX, metavar="POLICY",
                   help="how the network's output becomes an action: argmax (the paper's), sample (a draw from it, "
                   "seeded by the round's seed) or sample:T (at temperature T)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = program_parser("agent-client", "Collect demonstrations, evaluate, and run active learning against "
                            "ActiveNav servers.")  # fmt: skip
    parser.add_argument(
        "--timeout",
        type=float,
        metavar="S",
        help=f"seconds to wait for one reply from a server (default ${TIMEOUT_ENV}, else 60)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    c = sub.add_parser("collect", help="the teacher drives; store frames and actions as a data set")
    c.add_argument("--task", required=True, help="task name (the simulator lists its tasks)")
    c.add_argument("--frames", type=int, required=True, help="at least this many frames (whole episodes)")
    c.add_argument("--seed", type=int, default=TRAIN.start,
                   help="episode i plays the round with seed SEED + i (test sets: from 500000)")  # fmt: skip
    c.add_argument("--out", required=True, help="data set directory")
    c.add_argument("--teacher", choices=["memory", "visual"], default="memory", help="the teacher that drives")
    c.add_argument("--agents", type=int, default=16,
                   help="episodes played at once, in lock-step (two vectors per simulator)")  # fmt: skip
    c.add_argument("--resume", action="store_true", help="continue an existing data set")
    c.add_argument("--noise", type=float, default=0.0,
                   help="probability of performing a random action instead of the teacher's (labels stay the "
                   "teacher's): covers states off the teacher's path")  # fmt: skip
    c.add_argument(
        "--keep",
        type=float,
        default=1.0,
        help="store each frame with this probability: the frames come from more, different rounds",
    )
    c.add_argument("--noise-run", type=int, default=1, metavar="FRAMES",
                   help="each random action of --noise goes on for this many frames (runs of turns take targets out "
                   "of view, and the teacher's labels turn back to them; default 1)")  # fmt: skip
    c.add_argument("--goal", action="store_true",
                   help="store each frame's teacher target too (distance, bearing, frames unseen: the data set's "
                   "goal field, which `prediction-server train --aux-goal` learns from); ~6 %% slower")  # fmt: skip
    connection_options(c, predictor=False, model=False)

    e = sub.add_parser("evaluate", help="the network drives; success rate against the teacher on the same seeds")
    evaluate_options(e)

    a = sub.add_parser("active", help="active learning (the paper's Algorithm 1) with fine-tuning and hot swap")
    a.add_argument("--task", required=True, help="task name (the simulator lists its tasks)")
    a.add_argument("--init", "--model", dest="init", required=True, help="the starting model")
    a.add_argument("--data", required=True, help="the original demonstration data set")
    ad = ActiveConfig(task="", data="", run_dir="")
    a.add_argument("--beta", type=float, default=ad.beta,
                   help=f"entropy threshold, natural log, at most ln 3 = 1.10 (default {ad.beta:g})")  # fmt: skip
    a.add_argument("--iterations", type=int, default=ad.iterations, help=f"iterations (default {ad.iterations})")
    a.add_argument("--labels-per-iteration", type=int, default=ad.labels_per_iteration,
                   help=f"label budget per iteration, the same for every strategy (default "
                   f"{ad.labels_per_iteration})")  # fmt: skip
    a.add_argument("--max-frames-per-iteration", type=int, default=ad.max_frames_per_iteration,
                   help="stop acting after this many frames, budget spent or not (default 20x the budget)")  # fmt: skip
    a.add_argument("--agents", type=int, default=ad.agents, help="agents acting (and evaluating) in lock-step")
    a.add_argument("--strategy", choices=list(STRATEGIES), default=ad.strategy,
                   help="entropy (the paper), random at entropy's query rate, or dagger")  # fmt: skip
    a.add_argument("--teacher", choices=["memory", "visual"], default=ad.teacher, help="the teacher that answers")
    a.add_argument("--eval-rounds", type=int, default=ad.eval_rounds,
                   help="evaluation rounds per curve point (the evaluation range's first seeds)")  # fmt: skip
    a.add_argument("--epochs", type=int, default=ad.epochs, help="fine-tuning epochs per iteration")
    a.add_argument("--test", help="held-out data set for the test error")
    a.add_argument(
        "--train-arg",
        action="append",
        default=[],
        metavar="FLAG",
        help="extra flag for the fine-tuning `prediction-server train`, e.g. --train-arg=--lr=3e-4",
    )
    a.add_argument("--seed", type=int, default=ad.seed,
                   help="run seed 0..99: picks the acting rounds and the training seed")  # fmt: skip
    a.add_argument("--out", default=None, help="run directory (default runs/active-TASK-STRATEGY); reruns resume")
    connection_options(a, model=False)
    a.add_argument("--models-dir", help="the --predictor's models directory, holding --out (default: --out)")

    u = sub.add_parser("up", help="start the simulator and prediction servers locally until Ctrl-C")
    u.add_argument("--workers", type=int, default=1, help="simulator processes")
    u.add_argument("--model", help="model for the predictor (default: the shipped one; 'none' for no predictor)")

    d = sub.add_parser("demo", help="the whole system locally on the shipped model (the README's main job)")
    d.add_argument("--task", default="reach_flag", help="task to show (its shipped model is models/TASK.safetensors)")
    d.add_argument("--model", help="model file (default: the task's shipped model)")
    d.add_argument("--rounds", type=int, default=50, help="evaluation rounds")
    d.add_argument("--agents", type=int, default=16, help="rounds played at once, in lock-step")
    d.add_argument("--seed", type=int, default=DEMO.start, help="round r plays seed SEED + r")
    d.add_argument("--out", default="runs/demo", help="output directory (video, trajectories, rounds)")
    d.add_argument("--from-scratch", action="store_true", help="collect, train and then evaluate")
    policy_option(d)

    w = sub.add_parser("watch", help="annotated rounds of a model: its probabilities, entropy against β, the teacher")
    w.add_argument("--task", default="reach_flag", help="task to watch")
    w.add_argument("--model", help="model file (default: the task's shipped model)")
    w.add_argument("--seeds", help="comma-separated round seeds to watch (default: picked from --rounds evaluated)")
    w.add_argument("--rounds", type=int, default=20,
                   help="without --seeds: rounds evaluated first (network only) to pick from")  # fmt: skip
    w.add_argument("--count", type=int, default=3,
                   help="without --seeds: rounds watched (the first failed one among them, if any)")  # fmt: skip
    w.add_argument("--seed", type=int, default=DEMO.start, help="without --seeds: evaluated round r plays SEED + r")
    w.add_argument("--beta", type=float, default=ad.beta, help="the entropy threshold drawn on the panel")
    w.add_argument("--out", help="output directory (default runs/watch-TASK): watch.webm, watch.mp4, report.html")
    connection_options(w, model=False)
    policy_option(w)

    k = sub.add_parser("soak", help="N agents for M minutes against one simulator and predictor: errors, latency, RSS")
    k.add_argument("--task", default="reach_flag", help="task the agents play")
    k.add_argument("--model", help="model file (default: the task's shipped model)")
    k.add_argument("--agents", type=int, default=8, help="agents, each in its own thread with its own connections")
    k.add_argument("--minutes", type=float, default=10.0, help="how long")
    k.add_argument("--sim", help="simulator address host:port (default: start one locally; RSS is sampled then)")
    k.add_argument("--predictor", help="prediction server host:port (default: start one on --model)")

    b = sub.add_parser("bench", help="evaluation frames/s end to end against the CNN alone, in one run")
    b.add_argument("--task", default="reach_flag", help="task to evaluate")
    b.add_argument("--model", help="model file (default: the task's shipped model)")
    b.add_argument("--agents", type=int, default=16, help="lock-step agents (and the CNN's batch size)")
    b.add_argument("--rounds", type=int, default=200, help="evaluation rounds measured")
    b.add_argument("--seconds", type=float, default=3.0, help="time for the in-process CNN measurement")

    m = sub.add_parser("compare", help="evaluations on the same seeds, round by round against the first")
    m.add_argument("base", help="the base evaluation's per-round JSON lines (evaluate --out)")
    m.add_argument("others", nargs="+", metavar="other", help="evaluations of the same seeds to compare with it")
    m.add_argument(
        "--common",
        action="store_true",
        help="compare on the seeds every file holds (default: files of other seeds are refused)",
    )
    for command in (c, e, a, d, w, k, b, m):
        add_json_flag(command)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: a user error is one line on stderr and exit code 1 (`protocol.cli`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["evaluate"] and any(a.split("=")[0] in RESEARCH_EVALUATE for a in argv):
        argv[0] = "evaluate --shadow"  # the options moved with the analyses they ask for
    forwarded = forward_moved("agent-client", argv, MOVED)
    if forwarded is not None:
        return forwarded
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.timeout is not None:  # for every link of this command, and the processes it starts
        os.environ[TIMEOUT_ENV] = str(args.timeout)
    if args.command is None:
        parser.print_help()
        return 0
    return run_command("agent-client", args.command, lambda: COMMANDS[args.command](args), errors=(DatasetError,))


def _collect(args: argparse.Namespace) -> int:
    from agent_client.collect import collect

    with ExitStack() as stack:
        sims = _sims(args.sim) or [stack.enter_context(Stack(None, workers=min(args.agents, 2))).simulator]
        result = collect(sims, task=args.task, frames=args.frames, seed=args.seed, out=args.out,
                         teacher=args.teacher, agents=args.agents, resume=args.resume, noise=args.noise,
                         keep=args.keep, goal=args.goal, noise_run=args.noise_run)  # fmt: skip
    print(f"{result['samples']} frames in {args.out} ({result['new_episodes']} new episodes)")
    emit(result, args.json)
    return 0


def _model_or_shipped(model: str | None, task: str = "reach_flag") -> str:
    from agent_client.demo import shipped_model

    return model or shipped_model(task)


def _evaluate(args: argparse.Namespace) -> int:
    emit(evaluate_command(args), args.json)
    return 0


def evaluate_command(args: argparse.Namespace, **analysis: Any) -> dict[str, Any]:
    """`evaluate` with `evaluate_options`' arguments: play, print the summary, write the rounds, the sweep and the
    page; the summary. `analysis` goes to `agent_client.evaluate.evaluate` as it is (the research wing's
    evaluation passes its shadow and teacher options there)."""
    from agent_client.demo import serving
    from agent_client.evaluate import evaluate, load_records, success_curve
    from agent_client.plots import plot_lines, write_csv
    from agent_client.report import evaluation_page

    out = args.out or os.path.join("runs", f"eval-{args.task}.jsonl")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with ExitStack() as stack:
        sims = _sims(args.sim)
        predictor = args.predictor
        if not sims or not predictor:
            local = stack.enter_context(Stack(None if predictor else _model_or_shipped(args.model, args.task)))
            sims = sims or [local.simulator]
            predictor = predictor or local.predictor
        fraction = 1.0 if args.sweep else args.time_limit_fraction
        summary = evaluate(sims, predictor, task=args.task, rounds=args.rounds, seed=args.seed, agents=args.agents,
                           time_limit_fraction=fraction, teacher=args.teacher, policy=args.policy, out=out,
                           resume=args.resume, **analysis)  # fmt: skip
        model = serving(predictor)
    _print_summary(summary)
    base = os.path.splitext(out)[0]
    if args.sweep:
        fractions = [float(f) for f in args.sweep.split(",")]
        rows = success_curve(load_records(out), summary["time_limit"], fractions)
        write_csv(base + "-sweep.csv", rows)
        plot_lines(base + "-sweep.png", [r["fraction"] for r in rows],
                   {"network": [r["success_rate"] for r in rows], "teacher": [r["teacher_success_rate"] for r in rows]},
                   "fraction of the time limit", "success rate", f"{args.task}: success vs time limit")  # fmt: skip
        summary["sweep"] = rows
        print(f"curve: {base}-sweep.csv, {base}-sweep.png")
    summary["report"] = evaluation_page(base + ".html", summary, model, command_line(), out,
                                        base + "-sweep.png" if args.sweep else None)  # fmt: skip
    print(f"report: {summary['report']}")
    return summary


def _print_summary(s: dict) -> None:
    if "success_rate" in s:
        low, high = s["success_ci95"]
        mean = s["mean_frames_to_success"]
        mean = "-" if mean is None else f"{mean:.1f}"
        print(f"{s['task']}: success {s['success_rate'] * 100:.1f}% (95% CI {low * 100:.1f}-{high * 100:.1f}%) "
              f"over {s['rounds']} rounds; teacher {s['teacher_success_rate'] * 100:.1f}%; "
              f"mean frames to success {mean}; collisions/round {s['collisions_per_round']:.2f}; "
              f"policy {s['policy']}")  # fmt: skip
    else:
        print(f"{s['task']}: {s['disks_eaten']} disks in {s['rounds']} rounds ({s['disks_per_round']:.2f}/round); "
              f"teacher {s['teacher_disks_eaten']}; policy {s['policy']}")  # fmt: skip


def _active(args: argparse.Namespace) -> int:
    from agent_client.active import run_active

    run_dir = args.out or os.path.join("runs", f"active-{args.task}-{args.strategy}")
    cfg = ActiveConfig(task=args.task, data=args.data, run_dir=run_dir, beta=args.beta, iterations=args.iterations,
                       labels_per_iteration=args.labels_per_iteration,
                       max_frames_per_iteration=args.max_frames_per_iteration, strategy=args.strategy,
                       teacher=args.teacher, seed=args.seed, eval_rounds=args.eval_rounds, agents=args.agents,
                       epochs=args.epochs, test=args.test,
                       train_args=tuple(args.train_arg))  # fmt: skip
    os.makedirs(run_dir, exist_ok=True)
    with ExitStack() as stack:
        sims, predictor = _sims(args.sim), args.predictor
        if not sims or not predictor:
            # a predictor started here reads new models from the run directory (its --models-dir)
            local = stack.enter_context(
                Stack(None if predictor else args.init, predictor_args=["--models-dir", run_dir])
            )
            sims, predictor = sims or [local.simulator], predictor or local.predictor
        curve = run_active(cfg, sims[0], predictor, args.init, models_dir=args.models_dir if args.predictor else None)
    for row in curve:
        print(f"iteration {row['iteration']}: labels {row['labels']}, queried {row['queried']}, "
              f"success {row['success_rate']}, test error {row['test_error']}")  # fmt: skip
    print(f"curve: {run_dir}/curve.csv, {run_dir}/curve.png")
    emit({"run": run_dir, "curve": curve}, args.json)
    return 0


def _up(args: argparse.Namespace) -> int:
    model = None if args.model == "none" else _model_or_shipped(args.model)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Stack(model, workers=args.workers) as stack:
        print(f"simulator {stack.simulator}", flush=True)
        if model:
            print(f"predictor {stack.predictor}", flush=True)
        print("ready; Ctrl-C stops both", flush=True)
        while not stop.wait(0.5):
            for child in stack.children:
                if child.process.poll() is not None:
                    raise LaunchError(f"{child.name} exited with {child.process.returncode}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from agent_client.demo import demo

    result = demo(model=args.model, task=args.task, out=args.out, rounds=args.rounds, agents=args.agents,
                  seed=args.seed, from_scratch=args.from_scratch, policy=args.policy)  # fmt: skip
    emit(result, args.json)
    return 0


def _watch(args: argparse.Namespace) -> int:
    from agent_client.demo import watch

    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else None
    result = watch(task=args.task, model=args.model, seeds=seeds, rounds=args.rounds, count=args.count,
                   seed=args.seed, beta=args.beta, out=args.out or os.path.join("runs", f"watch-{args.task}"),
                   sim=_sims(args.sim), predictor=args.predictor, policy=args.policy)  # fmt: skip
    emit(result, args.json)
    return 0


def _soak(args: argparse.Namespace) -> int:
    from agent_client.soak import soak

    model = None if args.predictor else _model_or_shipped(args.model, args.task)
    result = soak(task=args.task, model=model, agents=args.agents, minutes=args.minutes, sim=args.sim,
                  predictor=args.predictor)  # fmt: skip
    memory = ", ".join(f"{name} RSS {m['min_mb']}–{m['max_mb']} MB (trend {m['trend_mb']:+} MB)"
                       for name, m in result["memory"].items() if m["min_mb"] is not None)  # fmt: skip
    print(f"{result['rounds']} rounds, {result['frames']} frames ({result['frames_per_s']}/s) in {result['seconds']} s "
          f"with {result['agents']} agents; {result['errors']} errors; step p50/p99 {result['step_ms']['p50']}/"
          f"{result['step_ms']['p99']} ms, predict {result['predict_ms']['p50']}/{result['predict_ms']['p99']} ms; "
          f"{memory}")  # fmt: skip
    emit(result, args.json)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from agent_client.bench import bench

    r = bench(task=args.task, model=_model_or_shipped(args.model, args.task), agents=args.agents, rounds=args.rounds,
              seconds=args.seconds)  # fmt: skip
    print(f"evaluation, {r['agents']} lock-step agents, network only: {r['evaluation_frames_per_s']:.0f} frames/s "
          f"({r['rounds']} rounds in {r['evaluation_seconds']} s; with the teacher's rounds "
          f"{r['evaluation_with_teacher_frames_per_s']:.0f}/s)\nthe CNN alone, in-process {r['cnn_precision']} "
          f"batch {r['agents']}: "
          f"{r['cnn_in_process_frames_per_s']:.0f} frames/s\nratio {r['ratio']:.2f} (goal >= {r['goal']})")  # fmt: skip
    emit(r, args.json)
    return 0


def _compare(args: argparse.Namespace) -> int:
    from agent_client.compare import compare, describe
    from agent_client.evaluate import load_records

    files = {}
    for path in [args.base, *args.others]:
        if path in files:
            raise ValueError(f"{path} is named twice")
        try:
            files[path] = load_records(path)
        except (OSError, ValueError, TypeError) as e:
            raise ValueError(f"{path} is not an evaluation's per-round JSON lines (evaluate --out): {e}") from None
    result = compare(files, common=args.common)
    print("\n".join(describe(result)))
    emit(result, args.json)
    return 0


COMMANDS = {"collect": _collect, "evaluate": _evaluate, "active": _active, "up": _up, "demo": _demo,
            "watch": _watch, "soak": _soak, "bench": _bench, "compare": _compare}  # fmt: skip
# commands that moved, kept for one release (CHANGELOG): each runs its new form
MOVED = {"reproduce": ("activenav-research", "reproduce"),
         "evaluate --shadow": ("activenav-research", "evaluate")}  # fmt: skip
RESEARCH_EVALUATE = ("--shadow", "--teacher-acts", "--teacher-from")  # `activenav-research evaluate`'s own


if __name__ == "__main__":
    sys.exit(main())
