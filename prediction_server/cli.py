"""`prediction-server`: serve a model, train one, create an untrained one, benchmark."""

from __future__ import annotations

import argparse
import json
import os
import sys


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = argparse.ArgumentParser(prog="prediction-server", description="Serve and train navigation networks.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    serve = sub.add_parser("serve", help="serve a model to many agents with dynamic batching")
    serve.add_argument("--model", required=True, help="model file to serve")
    serve.add_argument("--models-dir", help="directory load_model may read from (default: the model's directory)")
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=0, help="port (0 picks a free one; printed on stdout)")
    serve.add_argument("--max-batch", type=int, default=64, help="most frames in one forward pass")
    serve.add_argument("--max-wait-ms", type=float, default=2.0, help="longest wait for a fuller batch")
    serve.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    serve.add_argument("--precision", choices=["bf16", "fp32"], default="bf16", help="inference precision")
    serve.add_argument("--idle-timeout", type=float, default=600.0, help="close connections idle this long (s)")

    train = sub.add_parser("train", help="train (or fine-tune) a network on demonstration data sets")
    train.add_argument("--data", action="append", required=True, help="data set directory (repeatable)")
    train.add_argument("--test", action="append", default=[], help="held-out data set for the test error")
    train.add_argument("--network", help="network name (default paper_cnn, or the --init model's)")
    train.add_argument("--out", required=True, help="model file to write (atomically, best epoch)")
    train.add_argument("--init", help="start from this model's weights (fine-tuning)")
    train.add_argument("--epochs", type=int, default=10)
    train.add_argument("--batch-size", type=int, default=64)
    train.add_argument("--lr", type=float, default=1e-3)
    train.add_argument("--optimizer", choices=["adam", "sgd"], default="adam")
    train.add_argument("--momentum", type=float, default=0.0, help="SGD momentum (the paper: 0)")
    train.add_argument("--schedule", choices=["cosine", "constant"], default="cosine", help="learning-rate schedule")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--val-split", type=float, default=0.1, help="fraction of episodes held out")
    train.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    train.add_argument("--threads", type=int, default=None)
    train.add_argument("--weights-dtype", choices=["float32", "float16", "bfloat16"], default="float32")
    train.add_argument("--quiet", action="store_true", help="no progress bar or per-epoch lines")

    init = sub.add_parser("init", help="write an untrained model file (a starting point, or a test double)")
    init.add_argument("--network", default="paper_cnn")
    init.add_argument("--out", required=True)
    init.add_argument("--seed", type=int, default=0)

    bench = sub.add_parser("bench", help="model throughput, served throughput and latency, training speed")
    bench.add_argument("--seconds", type=float, default=2.0)
    bench.add_argument("--network", default="paper_cnn")
    bench.add_argument("--clients", default="1,4,16,64", help="comma-separated client counts")
    bench.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "serve":
        return _serve(args)
    if args.command == "train":
        from prediction_server.modelfile import ModelFileError
        from prediction_server.train import TrainConfig, train
        from protocol.dataset import DatasetError

        fields = {k: v for k, v in vars(args).items() if k != "command"}
        try:
            summary = train(TrainConfig(**fields))
        except (DatasetError, ModelFileError) as exc:
            print(f"prediction-server train: {exc}", file=sys.stderr)
            return 1
        print(json.dumps({k: summary.get(k) for k in ("version", "best_epoch", "val_error", "test_error")}))
        return 0
    if args.command == "init":
        import torch

        from prediction_server.modelfile import ModelSpec, save_model
        from prediction_server.networks import DEFAULT_ACTIONS

        torch.manual_seed(args.seed)
        spec = ModelSpec(args.network, {}, (90, 120), DEFAULT_ACTIONS, {"untrained": True, "seed": args.seed},
                         world=None)  # fmt: skip
        print(save_model(args.out, spec.build(), spec))
        return 0
    if args.command == "bench":
        from prediction_server.bench import main as bench_main

        return bench_main(args)
    parser.print_help()
    return 0


def _serve(args: argparse.Namespace) -> int:
    from prediction_server.modelfile import ModelFileError
    from prediction_server.server import PredictionServer

    models_dir = args.models_dir or os.path.dirname(os.path.abspath(args.model))
    try:
        server = PredictionServer(
            args.model, models_dir=models_dir, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms,
            precision=args.precision, threads=args.threads, idle_timeout=args.idle_timeout,
        )  # fmt: skip
    except ModelFileError as exc:
        print(f"prediction-server: {exc}", file=sys.stderr)
        return 2
    server.run(args.host, args.port)
    return 0


if __name__ == "__main__":
    sys.exit(main())
