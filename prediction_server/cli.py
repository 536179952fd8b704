"""`prediction-server`: serve a model, train one, create an untrained one, benchmark."""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from prediction_server.config import (
    BACKENDS,
    COMMAND_LINE,
    DEVICES,
    PRECISIONS,
    TrainConfig,
    device_name,
    recipe_fields,
)
from protocol.cli import add_json_flag, emit, forward_moved, program_parser, run_command
from protocol.plugins import add_import_flag, import_modules
from protocol.security import add_server_flags, server_options
from protocol.server import CONTROL_TOKEN_ENV, DEFAULT_IDLE_TIMEOUT, DEFAULT_MAX_CONNECTIONS


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = program_parser("prediction-server", "Serve and train navigation networks.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = sub.add_parser("serve", help="serve a model to many agents with dynamic batching")
    serve.add_argument("--model", required=True, help="model file to serve: ours (.safetensors), or an ONNX file "
                       "of the contract (.onnx, PROTOCOL.md; the onnx extra)")  # fmt: skip
    serve.add_argument("--models-dir", help="directory load_model may read from (default: the model's directory)")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; beyond loopback, "
                       "load_model needs --control-token)")  # fmt: skip
    serve.add_argument("--model-control", action="store_true",
                       help="allow load_model (hot swaps; off by default, as in Triton's explicit mode)")  # fmt: skip
    serve.add_argument("--control-token", default=os.environ.get(CONTROL_TOKEN_ENV) or None, metavar="TOKEN",
                       help=f"load_model must carry TOKEN (default ${CONTROL_TOKEN_ENV})")  # fmt: skip
    serve.add_argument("--port", type=int, default=0, help="port (0 picks a free one; printed on stdout)")
    serve.add_argument("--max-batch", type=int, default=64, help="most frames in one forward pass")
    serve.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait for a fuller batch")
    serve.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    serve.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="inference precision (default auto: bf16 where the CPU or GPU runs it natively, else fp32)",
    )
    serve.add_argument(
        "--device", type=device_name, default="cpu", metavar="|".join(DEVICES), help="auto: CUDA where present"
    )
    serve.add_argument("--backend", choices=("auto", *BACKENDS), default="torch",
                       help="how the network runs (docs/backends.md); auto: the fastest that passed this model's "
                       "gate on this CPU (agent-client gate), else torch")  # fmt: skip
    serve.add_argument("--calibration", metavar="DATASET",
                       help="teacher frames (a data set of agent-client collect) that the int8 backend is "
                       "calibrated on")  # fmt: skip
    add_import_flag(serve)
    add_server_flags(serve)
    serve.add_argument("--idle-timeout", type=float, default=DEFAULT_IDLE_TIMEOUT,
                       help=f"close connections idle this long, s (default {DEFAULT_IDLE_TIMEOUT:g})")  # fmt: skip
    serve.add_argument(
        "--max-connections",
        type=int,
        default=DEFAULT_MAX_CONNECTIONS,
        help=f"most connections at once; one more is refused (default {DEFAULT_MAX_CONNECTIONS})",
    )

    train = sub.add_parser("train", help="train (or fine-tune) a network on demonstration data sets",
                           description="Train a network; every knob beyond these options is a recipe's "
                           "(--recipe FILE, docs/recipes.md). A recurrent network trains on whole rounds from "
                           "--init's encoder, frozen.")  # fmt: skip
    train_options(train)
    add_json_flag(train)

    init = sub.add_parser("init", help="write an untrained model file (a starting point, or a test double)")
    init.add_argument("--network", default="paper_cnn", help="network name (the registered networks)")
    init.add_argument("--out", required=True, help="model file to write")
    init.add_argument("--seed", type=int, default=0, help="seed of the random initial weights")
    add_import_flag(init)
    add_json_flag(init)

    export = sub.add_parser("export", help="a model file as an ONNX file of the contract (PROTOCOL.md), checked "
                            "against it at fp32 before it is written; needs the onnx extra")  # fmt: skip
    export.add_argument("model", help="the model file (.safetensors) to export")
    export.add_argument("--out", required=True, help="the ONNX file to write")
    add_import_flag(export, "the model's network")
    add_json_flag(export)

    bench = sub.add_parser("bench", help="model throughput, served throughput and latency, training speed")
    bench.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    bench.add_argument("--network", default="paper_cnn", help="network to measure")
    bench.add_argument("--clients", default="1,4,16,64", help="comma-separated client counts")
    add_json_flag(bench)
    return parser


class Deprecated(argparse.Action):
    """An option that moved into recipes: still taken for one release, and recorded so that `_train` says so."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:  # fmt: skip
        setattr(namespace, self.dest, True if self.nargs == 0 else values)
        namespace.deprecated = [*getattr(namespace, "deprecated", []), (option_string, self.dest)]


def train_options(train: argparse.ArgumentParser) -> None:
    """`train`'s options: the main path's (`config.COMMAND_LINE`, `--recipe`, `--import`), each absent from the
    namespace unless given (so that a recipe's value holds where the command line says nothing); and, hidden,
    the recipe fields' old options."""
    d = TrainConfig(data=[], out="")
    given = argparse.SUPPRESS
    data = train.add_argument_group("data and model")
    data.add_argument("--data", action="append", required=True, default=given, help="data set directory (repeatable)")
    data.add_argument("--test", action="append", default=given, help="held-out data set for the test error")
    data.add_argument("--network", default=given, help="network name (default: paper_cnn, or the --init model's)")
    data.add_argument("--init", default=given, help="start from this model's weights (fine-tuning); a recurrent "
                      "network takes a trained frame network's encoder, frozen")  # fmt: skip
    data.add_argument("--out", required=True, default=given, help="model file to write (atomically, best epoch)")
    data.add_argument(
        "--recipe",
        default=given,
        metavar="FILE",
        help="a TOML recipe of the other knobs (docs/recipes.md); the options here override it",
    )
    add_import_flag(data)
    run = train.add_argument_group("training")
    run.add_argument("--epochs", type=int, default=given, help=f"passes over the data (default {d.epochs})")
    run.add_argument(
        "--batch-size",
        type=int,
        default=given,
        help=f"samples a step; rounds a step for a recurrent network (default {d.batch_size})",
    )
    run.add_argument("--lr", type=float, default=given, help=f"learning rate (default {d.lr:g})")
    run.add_argument("--seed", type=int, default=given, help=f"seed of weights, split and order (default {d.seed})")
    run.add_argument("--precision", choices=PRECISIONS, default=given,
                     help="autocast precision (default auto: bf16 where native, else fp32)")  # fmt: skip
    run.add_argument(
        "--device",
        type=device_name,
        default=given,
        metavar="|".join(DEVICES),
        help="default auto: CUDA where present; under torchrun each rank uses its LOCAL_RANK's GPU",
    )
    out = train.add_argument_group("output")
    out.add_argument(
        "--tensorboard",
        metavar="DIR",
        default=given,
        help="also write TensorBoard event files to DIR "
        "(train loss, validation and test error, samples/s, learning rate); needs the tensorboard extra",
    )
    out.add_argument("--quiet", action="store_true", default=given, help="no progress bar or per-epoch lines")
    for name, f in recipe_fields().items():
        if name in COMMAND_LINE:
            continue
        flag = "--" + name.replace("_", "-")
        boolean = f.type in (bool, "bool")
        train.add_argument(flag, dest=name, action=Deprecated, nargs=0 if boolean else None, default=given,
                           type=None if boolean else _field_type(name), help=argparse.SUPPRESS)  # fmt: skip


def _field_type(name: str) -> Any:
    from prediction_server.recipe import value_types

    return value_types(name)[0]


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The `TrainConfig` of a parsed `train` command line: the defaults, then the recipe, then the options given."""
    from prediction_server.recipe import check_recipe, read_recipe

    given = {k: v for k, v in vars(args).items() if k not in ("command", "json", "imports", "deprecated", "recipe")}
    recipe = read_recipe(args.recipe) if getattr(args, "recipe", None) else {}
    for option, name in getattr(args, "deprecated", []):
        value = str(given[name]).lower() if isinstance(given[name], bool) else repr(given[name])
        print(f"prediction-server train: {option} is deprecated and will be removed in the next release; write "
              f"`{name} = {value}` in the [train] table of a --recipe file (docs/recipes.md)",
              file=sys.stderr, flush=True)  # fmt: skip
    check_recipe({k: v for k, v in given.items() if k in recipe_fields() and k not in COMMAND_LINE}, "command line")
    return TrainConfig(**{**recipe, **given})


def main(argv: list[str] | None = None) -> int:
    """Entry point: a user error is one line on stderr and exit code 1 (`protocol.cli`)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    forwarded = forward_moved("prediction-server", argv, MOVED)
    if forwarded is not None:
        return forwarded
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from prediction_server.modelfile import ModelFileError
    from protocol.dataset import DatasetError

    return run_command("prediction-server", args.command, lambda: COMMANDS[args.command](args),
                       errors=(DatasetError, ModelFileError))  # fmt: skip


def _train(args: argparse.Namespace) -> int:
    from prediction_server.train import train

    import_modules(getattr(args, "imports", []))
    summary = train(train_config(args))
    if "rank" in summary:  # a torchrun rank other than 0: rank 0 reports
        return 0
    emit({k: summary.get(k) for k in ("version", "best_epoch", "val_error", "test_error")}, args.json)
    return 0


def _init(args: argparse.Namespace) -> int:
    import torch

    from prediction_server.modelfile import ModelSpec, save_model
    from prediction_server.networks import NETWORKS

    import_modules(args.imports)
    if args.network not in NETWORKS:
        raise ValueError(f"unknown network {args.network!r}; networks are {sorted(NETWORKS)}")
    torch.manual_seed(args.seed)
    # the frame shape of the default camera (ModelSpec's default); training takes it from the data instead
    spec = ModelSpec(args.network, training={"untrained": True, "seed": args.seed}, world=None)
    version = save_model(args.out, spec.build(), spec)
    print(f"{args.out}: untrained {args.network}, version {version}")
    emit({"model": args.out, "network": args.network, "version": version}, args.json)
    return 0


def _export(args: argparse.Namespace) -> int:
    from prediction_server.export import export_model

    import_modules(args.imports)
    summary = export_model(args.model, args.out)
    print(f"{args.out}: {summary['bytes'] / 1e6:.1f} MB; on {summary['frames']} frames the largest probability "
          f"difference is {summary['max_prob_difference']:.1e}, {summary['argmax_differs']} argmax differ")  # fmt: skip
    emit(summary, args.json)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from prediction_server.bench import main as bench_main

    emit(bench_main(args), args.json)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from prediction_server.backends import calibration_frames
    from prediction_server.server import PredictionServer

    import_modules(args.imports)

    models_dir = args.models_dir or os.path.dirname(os.path.abspath(args.model))
    server = PredictionServer(
        args.model, models_dir=models_dir, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
        precision=args.precision, threads=args.threads, idle_timeout=args.idle_timeout,
        max_connections=args.max_connections, device=args.device, model_control=args.model_control,
        control_token=args.control_token, backend=args.backend, **server_options(args),
        calibration=None if args.calibration is None else calibration_frames(args.calibration),
    )  # fmt: skip
    server.run(args.host, args.port)
    return 0


COMMANDS = {"serve": _serve, "train": _train, "init": _init, "export": _export, "bench": _bench}
# commands that moved, kept for one release (CHANGELOG): each runs its new form
MOVED = {"ensemble": ("activenav-research", "ensemble")}


if __name__ == "__main__":
    sys.exit(main())
