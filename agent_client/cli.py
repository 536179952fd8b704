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
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

from agent_client.active import ActiveConfig
from agent_client.launcher import IMPORT_ENV, LaunchError, Stack, importing
from agent_client.links import TIMEOUT_ENV
from agent_client.policy import ARGMAX, Policy
from agent_client.seeds import DEMO, EVAL, TRAIN
from agent_client.strategies import STRATEGIES
from protocol.cli import add_json_flag, command_line, emit, forward_moved, program_parser, run_command
from protocol.dataset import DatasetError
from protocol.security import ACCESS_TOKEN_ENV, TLS_CA_ENV, TLS_ENV


def _sims(value: str | None) -> list[str] | None:
    return [a.strip() for a in value.split(",") if a.strip()] if value else None


def _policy(value: str) -> Policy:
    try:
        return Policy.parse(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


SIM_ENV, PREDICTOR_ENV = "ACTIVENAV_SIM", "ACTIVENAV_PREDICTOR"


def import_option(p: Any) -> None:
    """`--import MODULE`: the servers a command starts import it first (`$ACTIVENAV_IMPORT`: `launcher.Stack`)."""
    p.add_argument("--import", dest="imports", action="append", default=None, metavar="MODULE",
                   help=f"the servers started here import MODULE first: a task or network of one's own "
                   f"(repeatable; ${IMPORT_ENV}, comma-separated)")  # fmt: skip


def connection_options(p: argparse.ArgumentParser, predictor: bool = True, model: bool = True) -> None:
    """The shared connection options, in one group (`--sim`, `--predictor`; `--timeout` is the program's), each
    also read from its environment variable; `--model` for a predictor started locally."""
    g = p.add_argument_group("connection (each also from its environment variable)")
    g.add_argument("--sim", default=os.environ.get(SIM_ENV) or None, metavar="HOST:PORT,...",
                   help=f"simulator address(es) (${SIM_ENV}; default: start one locally)")  # fmt: skip
    if predictor:
        g.add_argument("--predictor", default=os.environ.get(PREDICTOR_ENV) or None, metavar="HOST:PORT",
                       help=f"prediction server (${PREDICTOR_ENV}; default: start one on --model)")  # fmt: skip
    import_option(g)
    g.add_argument("--ray", metavar="auto|ADDRESS|local",
                   help="run the servers and the agents on a Ray cluster: auto joins $RAY_ADDRESS's, local starts "
                   "one here (the ray extra; docs/deployment.md)")  # fmt: skip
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


def _collect_options(p: argparse.ArgumentParser) -> None:
    """`collect`'s options."""
    p.add_argument("--task", required=True, help="task name (the simulator lists its tasks)")
    p.add_argument("--frames", type=int, required=True, help="at least this many frames (whole episodes)")
    p.add_argument("--seed", type=int, default=TRAIN.start,
                   help="episode i plays the round with seed SEED + i (test sets: from 500000)")  # fmt: skip
    p.add_argument("--out", required=True, help="data set directory")
    p.add_argument("--teacher", choices=["memory", "visual"], default="memory", help="the teacher that drives")
    p.add_argument("--agents", type=int, default=16,
                   help="episodes played at once, in lock-step (two vectors per simulator)")  # fmt: skip
    p.add_argument("--resume", action="store_true", help="continue an existing data set")
    p.add_argument("--noise", type=float, default=0.0,
                   help="probability of performing a random action instead of the teacher's (labels stay the "
                   "teacher's): covers states off the teacher's path")  # fmt: skip
    p.add_argument(
        "--keep",
        type=float,
        default=1.0,
        help="store each frame with this probability: the frames come from more, different rounds",
    )
    p.add_argument("--noise-run", type=int, default=1, metavar="FRAMES",
                   help="each random action of --noise goes on for this many frames (runs of turns take targets out "
                   "of view, and the teacher's labels turn back to them; default 1)")  # fmt: skip
    p.add_argument("--goal", action="store_true",
                   help="store each frame's teacher target too (distance, bearing, frames unseen: the data set's "
                   "goal field, which a training recipe's `aux_goal` learns from); ~6 %% slower")  # fmt: skip
    connection_options(p, predictor=False, model=False)


def _active_options(p: argparse.ArgumentParser) -> None:
    """`active`'s options."""
    p.add_argument("--task", required=True, help="task name (the simulator lists its tasks)")
    p.add_argument("--init", "--model", dest="init", required=True, help="the starting model")
    p.add_argument("--data", required=True, help="the original demonstration data set")
    ad = ActiveConfig(task="", data="", run_dir="")
    p.add_argument("--beta", type=float, default=ad.beta,
                   help=f"entropy threshold, natural log, at most ln 3 = 1.10 (default {ad.beta:g})")  # fmt: skip
    p.add_argument("--iterations", type=int, default=ad.iterations, help=f"iterations (default {ad.iterations})")
    p.add_argument("--labels-per-iteration", type=int, default=ad.labels_per_iteration,
                   help=f"label budget per iteration, the same for every strategy (default "
                   f"{ad.labels_per_iteration})")  # fmt: skip
    p.add_argument("--max-frames-per-iteration", type=int, default=ad.max_frames_per_iteration,
                   help="stop acting after this many frames, budget spent or not (default 20x the budget)")  # fmt: skip
    p.add_argument("--agents", type=int, default=ad.agents, help="agents acting (and evaluating) in lock-step")
    p.add_argument("--strategy", default=ad.strategy, metavar="NAME",
                   help=f"which frames the teacher labels: {', '.join(STRATEGIES)} (docs/strategies.md), or one "
                   "an --import registers")  # fmt: skip
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of the strategy, e.g. margin=0.1 (repeatable)")  # fmt: skip
    p.add_argument("--teacher", choices=["memory", "visual"], default=ad.teacher, help="the teacher that answers")
    p.add_argument("--eval-rounds", type=int, default=ad.eval_rounds,
                   help="evaluation rounds per curve point (the evaluation range's first seeds)")  # fmt: skip
    p.add_argument("--epochs", type=int, default=ad.epochs, help="fine-tuning epochs per iteration")
    p.add_argument("--test", help="held-out data set for the test error")
    p.add_argument(
        "--train-arg",
        action="append",
        default=[],
        metavar="FLAG",
        help="extra flag for the fine-tuning `prediction-server train`, e.g. --train-arg=--lr=3e-4",
    )
    p.add_argument("--seed", type=int, default=ad.seed,
                   help="run seed 0..99: picks the acting rounds and the training seed")  # fmt: skip
    p.add_argument("--out", default=None, help="run directory (default runs/active-TASK-STRATEGY); reruns resume")
    connection_options(p, model=False)
    p.add_argument("--models-dir", help="the --predictor's models directory, holding --out (default: --out)")


def _up_options(p: argparse.ArgumentParser) -> None:
    """`up`'s options."""
    import_option(p)
    p.add_argument("--workers", type=int, default=1, help="simulator processes")
    p.add_argument("--model", help="model for the predictor (default: the shipped one; 'none' for no predictor)")


def _demo_options(p: argparse.ArgumentParser) -> None:
    """`demo`'s options."""
    import_option(p)
    p.add_argument("--task", default="reach_flag", help="task to show (its shipped model is models/TASK.safetensors)")
    p.add_argument("--model", help="model file (default: the task's shipped model)")
    p.add_argument("--rounds", type=int, default=50, help="evaluation rounds")
    p.add_argument("--agents", type=int, default=16, help="rounds played at once, in lock-step")
    p.add_argument("--seed", type=int, default=DEMO.start, help="round r plays seed SEED + r")
    p.add_argument("--out", default="runs/demo", help="output directory (video, trajectories, rounds)")
    p.add_argument("--from-scratch", action="store_true", help="collect, train and then evaluate")
    policy_option(p)


def _watch_options(p: argparse.ArgumentParser) -> None:
    """`watch`'s options."""
    ad = ActiveConfig(task="", data="", run_dir="")
    p.add_argument("--task", default="reach_flag", help="task to watch")
    p.add_argument("--model", help="model file (default: the task's shipped model)")
    p.add_argument("--seeds", help="comma-separated round seeds to watch (default: picked from --rounds evaluated)")
    p.add_argument("--rounds", type=int, default=20,
                   help="without --seeds: rounds evaluated first (network only) to pick from")  # fmt: skip
    p.add_argument("--count", type=int, default=3,
                   help="without --seeds: rounds watched (the first failed one among them, if any)")  # fmt: skip
    p.add_argument("--seed", type=int, default=DEMO.start, help="without --seeds: evaluated round r plays SEED + r")
    p.add_argument("--beta", type=float, default=ad.beta, help="the entropy threshold drawn on the panel")
    p.add_argument("--out", help="output directory (default runs/watch-TASK): watch.webm, watch.mp4, report.html")
    connection_options(p, model=False)
    policy_option(p)


def _soak_options(p: argparse.ArgumentParser) -> None:
    """`soak`'s options."""
    p.add_argument("--task", default="reach_flag", help="task the agents play")
    p.add_argument("--model", help="model file (default: the task's shipped model)")
    p.add_argument("--agents", type=int, default=8, help="agents, each in its own thread with its own connections")
    p.add_argument("--minutes", type=float, default=10.0, help="how long")
    connection_options(p, model=False)  # RSS is sampled where the servers are started here


def _bench_options(p: argparse.ArgumentParser) -> None:
    """`bench`'s options."""
    p.add_argument("--task", default="reach_flag", help="task to evaluate")
    p.add_argument("--model", help="model file (default: the task's shipped model)")
    p.add_argument("--agents", type=int, default=16, help="lock-step agents (and the CNN's batch size)")
    p.add_argument("--rounds", type=int, default=200, help="evaluation rounds measured")
    p.add_argument("--seconds", type=float, default=3.0, help="time for the in-process CNN measurement")
    p.add_argument("--backend", default="auto", help="the predictor's --backend (docs/backends.md)")


def _gate_options(p: argparse.ArgumentParser) -> None:
    """`gate`'s options."""
    p.add_argument("--task", required=True, help="the task the model plays")
    p.add_argument("--model", help="model file (default: the task's shipped model)")
    p.add_argument("--backends", default="torch,compile,onnx,int8",
                   help="comma-separated backends to measure against torch in fp32 (docs/backends.md)")  # fmt: skip
    p.add_argument("--frames", type=int, default=5000, help="held-out teacher frames for the argmax agreement")
    p.add_argument("--rounds", type=int, default=1000, help="evaluation rounds per backend, the same seeds")


def _compare_options(p: argparse.ArgumentParser) -> None:
    """`compare`'s options."""
    p.add_argument("base", help="the base evaluation's per-round JSON lines (evaluate --out)")
    p.add_argument("others", nargs="+", metavar="other", help="evaluations of the same seeds to compare with it")
    p.add_argument(
        "--common",
        action="store_true",
        help="compare on the seeds every file holds (default: files of other seeds are refused)",
    )


def _export_options(p: argparse.ArgumentParser) -> None:
    """`export`'s options."""
    p.add_argument("data", help="the data set directory to export (rounds the teacher drove)")
    p.add_argument("--minari", required=True, metavar="DIR", help="write a Minari data set under DIR (its "
                   "MINARI_DATASETS_PATH); needs the minari extra")  # fmt: skip
    p.add_argument("--id", help="the Minari data set id (default activenav/TASK-NAME-v0)")
    p.add_argument("--teacher", choices=["memory", "visual"], default="memory",
                   help="the teacher that drove the rounds (they are replayed with it)")  # fmt: skip
    connection_options(p, predictor=False, model=False)


COMMAND_OPTIONS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {
    "collect": ("the teacher drives; store frames and actions as a data set", _collect_options),
    "evaluate": ("the network drives; success rate against the teacher on the same seeds", evaluate_options),
    "active": ("active learning (the paper's Algorithm 1) with fine-tuning and hot swap", _active_options),
    "up": ("start the simulator and prediction servers locally until Ctrl-C", _up_options),
    "demo": ("the whole system locally on the shipped model (the README's main job)", _demo_options),
    "watch": ("annotated rounds of a model: its probabilities, entropy against β, the teacher", _watch_options),
    "soak": ("N agents for M minutes against one simulator and predictor: errors, latency, RSS", _soak_options),
    "bench": ("evaluation frames/s end to end against the CNN alone, in one run", _bench_options),
    "gate": ("which backend may serve a model here: agreement, success and speed against fp32", _gate_options),
    "compare": ("evaluations on the same seeds, round by round against the first", _compare_options),
    "export": (
        "a data set in another format: Minari (the rounds replayed from their seeds and checked)",
        _export_options,
    ),
}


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
    parser.add_argument("--tls-ca", metavar="FILE",
                        help=f"speak TLS to the servers, trusting the CA in FILE (default ${TLS_CA_ENV}; "
                        f"${TLS_ENV}=1: the system's CAs); the servers want ${ACCESS_TOKEN_ENV} if they "
                        "ask for a token")  # fmt: skip
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (text, options) in COMMAND_OPTIONS.items():
        command = sub.add_parser(name, help=text)
        options(command)
        if name != "up":  # `up` runs until stopped; every other command ends in a summary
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
    if args.tls_ca is not None:  # as for the timeout: every connection of this command and its children
        os.environ[TLS_CA_ENV] = args.tls_ca
    if args.command is None:
        parser.print_help()
        return 0
    with importing(getattr(args, "imports", None)):  # for the servers this command starts (`launcher.Stack`)
        return run_command("agent-client", args.command, lambda: COMMANDS[args.command](args),
                           errors=(DatasetError,))  # fmt: skip


def _collect(args: argparse.Namespace) -> int:
    from agent_client.collect import collect

    players = None
    with ExitStack() as stack:
        if args.ray:
            from agent_client.ray_backend import cluster

            ray = stack.enter_context(cluster(args.ray))
            sims = ray.simulators
            options = {"teacher": args.teacher, "noise": args.noise, "keep": args.keep, "goal": args.goal,
                       "noise_run": args.noise_run}  # fmt: skip
            players = ray.episode_players(args.task, args.seed, options)
        sims = sims if args.ray else _sims(args.sim) or [
            stack.enter_context(Stack(None, workers=min(args.agents, 2))).simulator]  # fmt: skip
        result = collect(sims, task=args.task, frames=args.frames, seed=args.seed, out=args.out,
                         teacher=args.teacher, agents=args.agents, resume=args.resume, noise=args.noise,
                         keep=args.keep, goal=args.goal, noise_run=args.noise_run, players=players)  # fmt: skip
    print(f"{result['samples']} frames in {args.out} ({result['new_episodes']} new episodes)")
    emit(result, args.json)
    return 0


def _model_or_shipped(model: str | None, task: str = "reach_flag") -> str:
    from agent_client.demo import shipped_model

    return model or shipped_model(task)


def _evaluate(args: argparse.Namespace) -> int:
    emit(evaluate_command(args), args.json)
    return 0


def evaluate_command(args: argparse.Namespace, play: Callable[..., dict[str, Any]] | None = None) -> dict[str, Any]:
    """`evaluate` with `evaluate_options`' arguments: play, print the summary, write the rounds, the sweep and the
    page; the summary. `play` stands in for `agent_client.evaluate.evaluate`, with its arguments (the research
    wing's evaluation with its analyses)."""
    from agent_client.demo import serving
    from agent_client.evaluate import evaluate, load_records, success_curve
    from agent_client.plots import plot_lines, write_csv
    from agent_client.report import evaluation_page

    out = args.out or os.path.join("runs", f"eval-{args.task}.jsonl")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    players = None
    with ExitStack() as stack:
        sims = _sims(args.sim)
        predictor = args.predictor
        if args.ray:
            from agent_client.ray_backend import cluster

            ray = stack.enter_context(cluster(args.ray, model=_model_or_shipped(args.model, args.task)))
            sims, predictor = ray.simulators, ray.predictor
            players = ray.round_players(args.task, teacher=args.teacher, teacher_rounds=True, policy=args.policy)
        if not sims or not predictor:
            model = None if predictor else _model_or_shipped(args.model, args.task)
            local = stack.enter_context(Stack(model))
            sims = sims or [local.simulator]
            predictor = predictor or local.predictor
        fraction = 1.0 if args.sweep else args.time_limit_fraction
        summary = (play or evaluate)(sims, predictor, task=args.task, rounds=args.rounds, seed=args.seed,
                                     agents=args.agents, time_limit_fraction=fraction, teacher=args.teacher,
                                     policy=args.policy, out=out, resume=args.resume,
                                     **({"players": players} if players else {}))  # fmt: skip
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
    from protocol.plugins import import_modules

    import_modules(args.imports or [])  # here too: a strategy of one's own registers itself in this process
    params = []
    for pair in args.param:
        name, sep, value = pair.partition("=")
        try:
            params.append((name.strip(), float(value)))
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ValueError(f"--param {pair!r} is not NAME=NUMBER")
    run_dir = args.out or os.path.join("runs", f"active-{args.task}-{args.strategy}")
    cfg = ActiveConfig(task=args.task, data=args.data, run_dir=run_dir, beta=args.beta, iterations=args.iterations,
                       labels_per_iteration=args.labels_per_iteration,
                       max_frames_per_iteration=args.max_frames_per_iteration, strategy=args.strategy,
                       teacher=args.teacher, seed=args.seed, eval_rounds=args.eval_rounds, agents=args.agents,
                       epochs=args.epochs, test=args.test, train_args=tuple(args.train_arg),
                       params=tuple(params))  # fmt: skip
    os.makedirs(run_dir, exist_ok=True)
    with ExitStack() as stack:
        sims, predictor = _sims(args.sim), args.predictor
        models_dir = args.models_dir if args.predictor else None
        if args.ray:  # the servers on the cluster; the run directory on a filesystem its nodes share
            from agent_client.ray_backend import cluster

            ray = stack.enter_context(cluster(args.ray))
            predictor = ray.start_predictor(args.init, ["--model-control"], models_dir=run_dir)
            sims, models_dir = ray.simulators, run_dir
        if not sims or not predictor:
            # a predictor started here reads new models from the run directory (its --models-dir)
            local = stack.enter_context(
                Stack(None if predictor else args.init, predictor_args=["--models-dir", run_dir])
            )
            sims, predictor = sims or [local.simulator], predictor or local.predictor
        curve = run_active(cfg, sims[0], predictor, args.init, models_dir=models_dir)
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
              seconds=args.seconds, backend=args.backend)  # fmt: skip
    print(f"evaluation, {r['agents']} lock-step agents, network only: {r['evaluation_frames_per_s']:.0f} frames/s "
          f"({r['rounds']} rounds in {r['evaluation_seconds']} s; with the teacher's rounds "
          f"{r['evaluation_with_teacher_frames_per_s']:.0f}/s)\nthe CNN alone, in-process {r['backend']} "
          f"batch {r['agents']}: {r['cnn_in_process_frames_per_s']:.0f} frames/s\nratio {r['ratio']:.2f}")  # fmt: skip
    parts = ", ".join(f"{k} {ms:.2f} ms ({r['tick_share'][k]:.0%})" for k, ms in r["tick_ms"].items())
    print(f"a tick ({r['ticks']} of them): {parts}")
    emit(r, args.json)
    return 0


def _gate(args: argparse.Namespace) -> int:
    from agent_client.gate import gate

    r = gate(_model_or_shipped(args.model, args.task), task=args.task, frames=args.frames, rounds=args.rounds,
             backends=[b for b in args.backends.split(",") if b])  # fmt: skip
    print(f"{r['cpu']}: {r['frames']} frames, {r['rounds']} rounds; reference {r['reference']} success "
          f"{r['reference_success']:.3f}")  # fmt: skip
    for key, row in r["backends"].items():
        if "error" in row:
            print(f"  {key:14s} did not serve: {row['error']}")
            continue
        print(
            f"  {key:14s} {row['frames_per_s']:7.0f} frames/s  agreement {row['agreement']:.4f}  success "
            f"{row['success']:.3f} (won {row['won']}, lost {row['lost']})  {'passed' if row['passed'] else 'FAILED'}"
        )
    print(f"choice: {r['choice']} (written to {r['gate']}; serve --backend auto reads it)")
    emit(r, args.json)
    return 0


def _export(args: argparse.Namespace) -> int:
    from agent_client.minari_export import export_minari

    with ExitStack() as stack:
        sim = (_sims(args.sim) or [stack.enter_context(Stack(None)).simulator])[0]
        result = export_minari(args.data, args.minari, sim=sim, dataset_id=args.id, teacher=args.teacher)
    print(f"{result['dataset_id']}: {result['episodes']} episodes, {result['steps']} steps under {result['path']} "
          f"({result['checked_frames']} stored frames checked against the replay)")  # fmt: skip
    emit(result, args.json)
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
            "watch": _watch, "soak": _soak, "bench": _bench, "compare": _compare,
            "export": _export, "gate": _gate}  # fmt: skip
# commands that moved, kept for one release (CHANGELOG): each runs its new form
MOVED = {"reproduce": ("activenav-research", "reproduce"),
         "evaluate --shadow": ("activenav-research", "evaluate")}  # fmt: skip
RESEARCH_EVALUATE = ("--shadow", "--teacher-acts", "--teacher-from")  # `activenav-research evaluate`'s own


if __name__ == "__main__":
    sys.exit(main())
