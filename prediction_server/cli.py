"""`prediction-server`: serve a model, train one, create an untrained one, benchmark."""

from __future__ import annotations

import argparse
import os
import sys

from prediction_server.config import PRECISIONS, TrainConfig
from protocol.cli import add_json_flag, emit, run_command
from protocol.server import CONTROL_TOKEN_ENV, DEFAULT_IDLE_TIMEOUT, DEFAULT_MAX_CONNECTIONS


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = argparse.ArgumentParser(prog="prediction-server", description="Serve and train navigation networks.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = sub.add_parser("serve", help="serve a model to many agents with dynamic batching")
    serve.add_argument("--model", required=True, help="model file to serve")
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
    serve.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N, or auto (CUDA where present)")
    serve.add_argument("--idle-timeout", type=float, default=DEFAULT_IDLE_TIMEOUT,
                       help=f"close connections idle this long, s (default {DEFAULT_IDLE_TIMEOUT:g})")  # fmt: skip
    serve.add_argument(
        "--max-connections",
        type=int,
        default=DEFAULT_MAX_CONNECTIONS,
        help=f"most connections at once; one more is refused (default {DEFAULT_MAX_CONNECTIONS})",
    )

    train = sub.add_parser("train", help="train (or fine-tune) a network on demonstration data sets")
    train.add_argument("--data", action="append", required=True, help="data set directory (repeatable)")
    train.add_argument("--test", action="append", default=[], help="held-out data set for the test error")
    train.add_argument("--network", help="network name (default paper_cnn, or the --init model's)")
    train.add_argument("--out", required=True, help="model file to write (atomically, best epoch)")
    train.add_argument("--init", help="start from this model's weights (fine-tuning); a recurrent network "
                       "(paper_gru, rgb_gru) takes a trained paper_cnn's / rgb_cnn's encoder, frozen")  # fmt: skip
    d = TrainConfig(data=[], out="")
    train.add_argument("--epochs", type=int, default=d.epochs, help=f"passes over the data (default {d.epochs})")
    train.add_argument(
        "--batch-size",
        type=int,
        default=d.batch_size,
        help=f"samples a step; rounds a step for a recurrent network (default {d.batch_size})",
    )
    train.add_argument("--lr", type=float, default=d.lr, help=f"learning rate (default {d.lr:g})")
    train.add_argument("--optimizer", choices=["adam", "sgd"], default=d.optimizer, help="optimizer (the paper: sgd)")
    train.add_argument("--momentum", type=float, default=d.momentum, help="SGD momentum (the paper: 0)")
    train.add_argument("--schedule", choices=["cosine", "constant"], default=d.schedule,
                       help="learning-rate schedule (cosine decays to 0 over the epochs)")  # fmt: skip
    train.add_argument("--seed", type=int, default=d.seed, help="seed of weights, split and order")
    train.add_argument("--val-split", type=float, default=d.val_split,
                       help=f"fraction of episodes held out for validation (default {d.val_split:g})")  # fmt: skip
    train.add_argument("--precision", choices=PRECISIONS, default=d.precision,
                       help="autocast precision (default auto: bf16 where native, else fp32)")  # fmt: skip
    train.add_argument("--threads", type=int, default=d.threads, help="torch threads (default: all cores)")
    train.add_argument("--weights-dtype", choices=["float32", "float16", "bfloat16"], default=d.weights_dtype,
                       help="dtype of the saved weights (default float32)")  # fmt: skip
    train.add_argument("--quiet", action="store_true", help="no progress bar or per-epoch lines")
    train.add_argument(
        "--device",
        choices=["auto", "cpu", "cuda"],
        default=d.device,
        help="auto: CUDA where present; under torchrun each rank uses its LOCAL_RANK's GPU",
    )
    train.add_argument("--tensorboard", metavar="DIR", help="also write TensorBoard event files to DIR (train loss, "
                       "validation and test error, samples/s, learning rate); needs the tensorboard extra")  # fmt: skip
    train.add_argument("--code-cache", metavar="DIR", help="a recurrent network: keep the frozen encoder's codes of "
                       "each data-set shard in DIR and reuse them (keyed by shard, encoder weights, precision, "
                       "threads and torch version)")  # fmt: skip
    train.add_argument("--aux-goal", type=float, default=d.aux_goal, metavar="WEIGHT",
                       help="a recurrent network: also fit, from its memory, where the teacher's target is (bearing "
                       "and distance, from data collected with --goal; also while it is out of view), with this "
                       "weight beside the policy's loss; the extra layer is not saved (default 0: off)")  # fmt: skip
    train.add_argument("--action-dropout", type=float, default=d.action_dropout, metavar="P",
                       help="a network that reads the previous action (rgb_gru_act, rgb_gru_track): in training, "
                       "hide it (feed zeros) at each frame with probability P, so that the policy cannot lean on it "
                       "alone and copy its last action (default 0)")  # fmt: skip
    train.add_argument("--unseen-weight", type=float, default=d.unseen_weight, metavar="W",
                       help="a recurrent network: weight the policy's loss W times on the frames where the teacher "
                       "heads for a target out of view (data collected with --goal), which its demonstrations hold "
                       "few of (default 1: every frame alike)")  # fmt: skip
    train.add_argument("--steer-weight", type=float, default=d.steer_weight, metavar="W",
                       help="a recurrent network: weight the policy's loss W times on the frames where the teacher "
                       "turns towards a target in view (data collected with --goal), where a target is off the "
                       "heading: few frames (default 1: every frame alike)")  # fmt: skip
    train.add_argument("--steer-from-deg", type=float, default=d.steer_from_deg, metavar="DEG",
                       help="with --steer-weight: only where the teacher's target is at least DEG degrees off the "
                       "heading (default 0: every turn; the teacher turns from 3): 10 leaves out the late turns, "
                       "which cost eat_disks' network no disks, and keeps the wide ones, which do")  # fmt: skip
    train.add_argument("--search-weight", type=float, default=d.search_weight, metavar="W",
                       help="a recurrent network: weight the policy's loss W times on the frames where the teacher "
                       "heads for no target (it searches; data collected with --goal); with --mirror, 2 keeps "
                       "search and heading in the balance they have without it (default 1)")  # fmt: skip
    train.add_argument("--mirror", action="store_true",
                       help="a recurrent network: also learn every training round mirrored left to right (frames "
                       "flipped, turns swapped; data collected with --goal: the mirrored rounds' search frames, "
                       "where the teacher always turns left, are left out of the loss); a frame network: learn a "
                       "random half of each epoch's frames mirrored, never those where the teacher searches (data "
                       "collected with --goal; without it, any frame)")  # fmt: skip
    train.add_argument("--dagger-search-weight", type=float, default=d.dagger_search_weight, metavar="W",
                       help="a recurrent network: weight the policy's loss W times on the frames where the teacher "
                       "heads for no target (it searches) in rounds another policy drove (source dagger; data "
                       "with --goal); 0 leaves those labels out, the frames still feed the memory "
                       "(default 1)")  # fmt: skip
    train.add_argument("--code-dropout", type=float, default=d.code_dropout, metavar="P",
                       help="a recurrent network: in training, drop each number of the frozen encoder's output "
                       "with probability P (the rest scaled by 1 / (1 - P)), against a memory that overfits its "
                       "rounds; play and the errors read every number (default 0: off)")  # fmt: skip
    train.add_argument("--memory", type=int, default=d.memory, metavar="UNITS",
                       help="a new recurrent network: units of its memory, each GRU's (default: the network's, 128); "
                       "recorded in the model file")  # fmt: skip
    train.add_argument("--encoder-only", action="store_true",
                       help="a recurrent network: take only the encoder from --init, even from a model of the same "
                       "network (its memory starts fresh); a frame network (--network): take --init's encoder (a "
                       "frame or recurrent model's) and train it, its output layer new")  # fmt: skip
    add_json_flag(train)

    ensemble = sub.add_parser("ensemble", help="one model of several recurrent models on one frozen encoder, "
                              "acting by their average policy (nothing is trained)")  # fmt: skip
    ensemble.add_argument("models", nargs="+", metavar="MODEL", help="two or more model files of one recurrent "
                          "network, trained on the same frozen encoder (train --init M --encoder-only)")  # fmt: skip
    ensemble.add_argument("--out", required=True, help="model file to write")
    ensemble.add_argument("--weights-dtype", choices=["float32", "float16", "bfloat16"], default="float32",
                          help="dtype of the saved weights (default float32: each member's own)")  # fmt: skip
    add_json_flag(ensemble)

    init = sub.add_parser("init", help="write an untrained model file (a starting point, or a test double)")
    init.add_argument("--network", default="paper_cnn", help="network name (the registered networks)")
    init.add_argument("--out", required=True, help="model file to write")
    init.add_argument("--seed", type=int, default=0, help="seed of the random initial weights")
    add_json_flag(init)

    bench = sub.add_parser("bench", help="model throughput, served throughput and latency, training speed")
    bench.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    bench.add_argument("--network", default="paper_cnn", help="network to measure")
    bench.add_argument("--clients", default="1,4,16,64", help="comma-separated client counts")
    add_json_flag(bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: a user error is one line on stderr and exit code 1 (`protocol.cli`)."""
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
    from prediction_server.train import TrainConfig, train

    fields = {k: v for k, v in vars(args).items() if k not in ("command", "json")}
    summary = train(TrainConfig(**fields))
    if "rank" in summary:  # a torchrun rank other than 0: rank 0 reports
        return 0
    emit({k: summary.get(k) for k in ("version", "best_epoch", "val_error", "test_error")}, args.json)
    return 0


def _init(args: argparse.Namespace) -> int:
    import torch

    from prediction_server.modelfile import ModelSpec, save_model
    from prediction_server.networks import NETWORKS

    if args.network not in NETWORKS:
        raise ValueError(f"unknown network {args.network!r}; networks are {sorted(NETWORKS)}")
    torch.manual_seed(args.seed)
    # the frame shape of the default camera (ModelSpec's default); training takes it from the data instead
    spec = ModelSpec(args.network, training={"untrained": True, "seed": args.seed}, world=None)
    version = save_model(args.out, spec.build(), spec)
    print(f"{args.out}: untrained {args.network}, version {version}")
    emit({"model": args.out, "network": args.network, "version": version}, args.json)
    return 0


def _ensemble(args: argparse.Namespace) -> int:
    from prediction_server.ensemble import ensemble_models

    summary = ensemble_models(args.models, args.out, args.weights_dtype)
    print(f"{args.out}: {summary['network']} of {summary['heads']} members, version {summary['version']}, "
          f"{summary['bytes'] / 1e6:.1f} MB")  # fmt: skip
    emit(summary, args.json)
    return 0


def _bench(args: argparse.Namespace) -> int:
    from prediction_server.bench import main as bench_main

    emit(bench_main(args), args.json)
    return 0


def _serve(args: argparse.Namespace) -> int:
    from prediction_server.server import PredictionServer

    models_dir = args.models_dir or os.path.dirname(os.path.abspath(args.model))
    server = PredictionServer(
        args.model, models_dir=models_dir, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
        precision=args.precision, threads=args.threads, idle_timeout=args.idle_timeout,
        max_connections=args.max_connections, device=args.device, model_control=args.model_control,
        control_token=args.control_token,
    )  # fmt: skip
    server.run(args.host, args.port)
    return 0


COMMANDS = {"serve": _serve, "train": _train, "init": _init, "ensemble": _ensemble, "bench": _bench}


if __name__ == "__main__":
    sys.exit(main())
