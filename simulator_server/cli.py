"""`simulator-server`: serve sessions over TCP, benchmark, measure the teachers' time limits, save example frames."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from typing import Any

from protocol.cli import add_json_flag, emit, forward_moved, program_parser, run_command
from protocol.plugins import add_import_flag, import_modules
from protocol.security import add_server_flags, server_options
from protocol.server import DEFAULT_IDLE_TIMEOUT, DEFAULT_MAX_CONNECTIONS
from simulator_server.config import DEFAULT_MAX_ENVIRONMENTS, CameraConfig, WorldConfig, replace_nested
from simulator_server.tasks import TASKS
from simulator_server.teacher import TEACHER_MODES


def _add_camera(parser: argparse.ArgumentParser) -> None:
    cam = CameraConfig()
    parser.add_argument("--width", type=int, default=cam.width, help=f"frame width in pixels (default {cam.width})")
    parser.add_argument("--height", type=int, default=cam.height, help=f"frame height in pixels (default {cam.height})")
    parser.add_argument(
        "--fov", type=float, default=cam.fov_deg, help=f"horizontal field of view, degrees (default {cam.fov_deg})"
    )
    parser.add_argument(
        "--eye-height",
        type=float,
        default=cam.eye_height,
        help=f"camera height above the floor, metres (default {cam.eye_height})",
    )
    parser.add_argument("--pitch", type=float, default=cam.pitch_deg,
                        help=f"camera pitch down, degrees, as a vertical shear (default {cam.pitch_deg})")  # fmt: skip


def _config(args: argparse.Namespace) -> WorldConfig:
    if args.width < 16 or args.height < 16 or args.height % 2:
        raise ValueError("frame must be at least 16x16 with an even height")
    wall = WorldConfig().room.wall_height
    if not 0 < args.eye_height < wall or not -30 <= args.pitch <= 30:
        raise ValueError(f"--eye-height must be in (0, {wall}) m and --pitch in -30..30 degrees")
    camera = {"width": args.width, "height": args.height, "fov_deg": args.fov, "eye_height": args.eye_height,
              "pitch_deg": args.pitch}  # fmt: skip
    return replace_nested(WorldConfig(), camera=camera)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = program_parser("simulator-server", "The ActiveNav first-person simulator.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = sub.add_parser("serve", help="serve one environment per TCP connection")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=0, help="port (0 picks a free one; printed on stdout)")
    serve.add_argument("--workers", type=int, default=1, help="processes sharing the port (SO_REUSEPORT)")
    serve.add_argument("--idle-timeout", type=float, default=DEFAULT_IDLE_TIMEOUT,
                       help=f"close connections idle this long, s (default {DEFAULT_IDLE_TIMEOUT:g})")  # fmt: skip
    serve.add_argument(
        "--max-connections",
        type=int,
        default=DEFAULT_MAX_CONNECTIONS,
        help=f"most connections at once; one more is refused (default {DEFAULT_MAX_CONNECTIONS})",
    )
    serve.add_argument(
        "--max-environments",
        type=int,
        default=DEFAULT_MAX_ENVIRONMENTS,
        help=f"most environments, all sessions together (default {DEFAULT_MAX_ENVIRONMENTS})",
    )
    own = ", ".join(f"{name} {task.time_limit}" for name, task in TASKS.items())
    serve.add_argument("--time-limit", action="append", default=[], metavar="TASK=FRAMES",
                       help=f"a task's time limit in frames, every round (repeatable; default: {own})")  # fmt: skip
    add_import_flag(serve, "tasks: `register_task`")
    serve.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    add_server_flags(serve)
    _add_camera(serve)

    bench = sub.add_parser("bench", help="steps/s in-process and over TCP")
    bench.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    bench.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks")
    add_json_flag(bench)
    bench.add_argument("--no-tcp", action="store_true", help="in-process figures only")
    bench.add_argument("--fairness", action="store_true",
                       help="instead: a bystander's step latency while another connection pipelines work")  # fmt: skip
    bench.add_argument("--rounds", type=int, default=3, help="with --fairness: rounds of each attack (the median "
                       "is reported)")  # fmt: skip

    limits = sub.add_parser("time-limits", help="run the teacher on seeded rounds; print success and longest round")
    limits.add_argument("--rounds", type=int, default=1000, help="rounds per task and teacher")
    limits.add_argument("--seed", "--first-seed", dest="seed", type=int, default=0, help="round r plays seed SEED + r")
    limits.add_argument("--tasks", default=",".join(TASKS), help="comma-separated tasks")
    limits.add_argument("--modes", default=",".join(TEACHER_MODES), help="comma-separated teacher modes")
    limits.add_argument("--limit", type=int, default=5000, help="frames allowed while measuring")
    limits.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    add_json_flag(limits)

    frames = sub.add_parser(
        "frames",
        help="save example first-person frames (the first, and two on the way to the last target reached) and "
        "the top-down view of a teacher round of every task as PNG",
    )
    frames.add_argument("--out", default="docs", help="directory (default docs/)")
    frames.add_argument("--seed", type=int, default=7, help="the round's seed")
    _add_camera(frames)
    add_json_flag(frames)
    return parser


def time_limits(pairs: list[str]) -> dict[str, int]:
    """`--time-limit TASK=FRAMES` values as {task: frames}; an unknown task or a limit under 1 frame is a
    `ValueError`."""
    limits = {}
    for pair in pairs:
        task, sep, value = pair.partition("=")
        if not sep or not value.strip().isdigit():
            raise ValueError(f"--time-limit takes TASK=FRAMES, got {pair!r}")
        if task not in TASKS:
            raise ValueError(f"--time-limit: unknown task {task!r}; tasks are {sorted(TASKS)}")
        frames = int(value)
        if frames < 1:
            raise ValueError(f"--time-limit {pair}: a round needs at least 1 frame")
        limits[task] = frames
    return limits


def _serve(args: argparse.Namespace) -> int:
    from simulator_server.server import SimulatorServer

    import_modules(args.imports)  # before the time limits are read: they may name its tasks
    config = replace_nested(_config(args), task={"time_limits": time_limits(args.time_limit)})
    if args.workers <= 1 or args.worker:
        server = SimulatorServer(config, idle_timeout=args.idle_timeout, max_connections=args.max_connections,
                                 max_environments=args.max_environments, **server_options(args))  # fmt: skip
        server.run(args.host, args.port, reuse_port=args.worker, announce=True)
        return 0
    return _serve_workers(args)


def _serve_workers(args: argparse.Namespace) -> int:
    """N worker processes on one port: the parent reserves the port, the kernel spreads connections."""
    import socket

    if args.port:  # SO_REUSEPORT would let this group share a port another group serves: refuse instead
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((args.host, args.port))
            except OSError as exc:
                raise OSError(f"cannot serve on {args.host}:{args.port}: {exc.strerror} (another server?)") from None
    reserve = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    reserve.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    reserve.bind((args.host, args.port))  # bound, never listening: it holds the port, takes no connections
    host, port = reserve.getsockname()[:2]
    # each worker gets this command's own arguments (the last --host/--port win: the reserved ones)
    argv = [sys.executable, "-m", "simulator_server.cli", *args.argv, "--worker", "--host", host, "--port", str(port)]
    children = [subprocess.Popen(argv, stdout=subprocess.PIPE, text=True) for _ in range(args.workers)]
    stopping = False

    def stop(signum: int, frame: object) -> None:
        nonlocal stopping
        stopping = True
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    for child in children:
        assert child.stdout is not None
        line = child.stdout.readline()
        if not line.startswith("listening on"):
            stop(0, None)
            raise RuntimeError(f"a worker failed to start: {line!r}")
    print(f"listening on {host}:{port}", flush=True)
    codes = [child.wait() for child in children]
    reserve.close()
    return 0 if stopping or not any(codes) else 1


def _frames(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from simulator_server.env import NavigationEnv

    os.makedirs(args.out, exist_ok=True)
    config = _config(args)
    written = {}
    for task in TASKS:
        env = NavigationEnv(task, config=config)
        frame, _ = env.reset(seed=args.seed)
        played, scored = [frame], 0
        done = False
        while not done:
            frame, _, terminated, truncated, info = env.step(env.teacher_action())
            done = terminated or truncated
            played.append(frame)
            if set(info["events"]) - {"collision"}:
                scored = len(played) - 2  # the frame before the target was reached (or a disk eaten)
        n = len(played) - 1
        # the first frame, one two thirds of the way there, and the target close up
        last = scored or max(n - 1, 0)
        strip = np.concatenate([played[0], played[2 * last // 3], played[last]], axis=1)
        cv2.imwrite(os.path.join(args.out, f"{task}.png"), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR))
        cv2.imwrite(os.path.join(args.out, f"{task}_top.png"), cv2.cvtColor(env.render_top(200), cv2.COLOR_RGB2BGR))
        print(f"{task}: {n} frames of teacher play -> {args.out}/{task}.png, {args.out}/{task}_top.png")
        written[task] = {"frames": n, "strip": f"{args.out}/{task}.png", "top": f"{args.out}/{task}_top.png"}
    emit(written, args.json)
    return 0


def _time_limits(args: argparse.Namespace) -> int:
    from simulator_server.timelimits import measure

    results = []
    for task in _tasks(args.tasks):
        for mode in _modes(args.modes):
            summary = measure(task, mode, args.rounds, args.seed, args.limit, args.workers)
            results.append(summary)
            print(
                f"{task:22s} {mode:7s} success {summary['success_rate'] * 100:6.2f}%"
                f"  longest {summary['longest_success_frames']:5d}"
                f"  mean {summary['mean_frames']:7.1f} frames  score {summary['mean_score']:.2f}"
                f"  collisions/round {summary['collisions_per_round']:.2f}  -> limit {summary['suggested_limit']}",
                flush=True,
            )
    emit({"results": results}, args.json)
    return 0


def names(value: str, known: Any, what: str) -> list[str]:
    """A comma-separated list of names, each one of `known` (a clear `ValueError` otherwise)."""
    names = [n.strip() for n in value.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise ValueError(f"unknown {what}(s) {unknown}; {what}s are {sorted(known)}")
    return names


def _tasks(value: str) -> list[str]:
    return names(value, TASKS, "task")


def _modes(value: str) -> list[str]:
    return names(value, TEACHER_MODES, "teacher mode")


def _bench(args: argparse.Namespace) -> int:
    if args.fairness:
        return _fairness(args)
    from simulator_server.bench import main as bench_main

    emit(bench_main(args), args.json)
    return 0


def _fairness(args: argparse.Namespace) -> int:
    from simulator_server.fairness import main as fairness_main

    result = fairness_main(args.rounds)
    base = result["unloaded"]
    print(f"bystander alone: p50 {base['p50_ms']} ms, p99 {base['p99_ms']} ms")
    for row in result["attacks"]:
        print(
            f"{row['attack']:>8} (bursts of {row['burst']}): p50 {row['p50_ms']} ms, p99 {row['p99_ms']} ms "
            f"({row['p99_ratio']}x alone; goal {row['goal_ms']} ms: {'met' if row['meets_goal'] else 'MISSED'})"
        )
    emit(result, args.json)
    return 0


COMMANDS = {"serve": _serve, "bench": _bench, "time-limits": _time_limits, "frames": _frames}
# commands that moved, kept for one release (CHANGELOG): each runs its new form
MOVED = {"fairness": ("simulator-server", "bench", "--fairness"),
         "visibility": ("activenav-research", "visibility"),
         "teacher-ablations": ("activenav-research", "teacher-ablations")}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point: a user error is one line on stderr and exit code 1 (`protocol.cli`)."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    forwarded = forward_moved("simulator-server", argv, MOVED)
    if forwarded is not None:
        return forwarded
    args = parser.parse_args(argv)
    args.argv = argv  # `serve --workers` hands its own arguments to its workers
    if args.command is None:
        parser.print_help()
        return 0
    return run_command("simulator-server", args.command, lambda: COMMANDS[args.command](args))


if __name__ == "__main__":
    sys.exit(main())
