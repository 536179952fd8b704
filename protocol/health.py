"""`python -m protocol.health HOST:PORT [--expect KIND]`: exit 0 if a server there answers `hello`.

For container health checks and scripts; prints one line either way.
"""

from __future__ import annotations

import argparse
import sys

from protocol.client import Client
from protocol.errors import ProtocolError


def build_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    parser = argparse.ArgumentParser(prog="python -m protocol.health", description=__doc__.split("\n\n")[0])
    parser.add_argument("address", help="host:port")
    parser.add_argument("--expect", help="the server kind that must answer (simulator, predictor)")
    parser.add_argument("--timeout", type=float, default=3.0)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    args = build_parser().parse_args(argv)
    try:
        with Client.connect(args.address, name="health", expect=args.expect, timeout=args.timeout,
                            connect_timeout=args.timeout) as client:  # fmt: skip
            info = client.server_info
    except (ConnectionError, ProtocolError, TimeoutError, ValueError) as exc:
        print(f"unhealthy: {exc}")
        return 1
    print(f"healthy: {info['server']} {info['version']} at {args.address}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
