"""`agent-client`: the command group (its subcommands arrive with the agent client issue)."""

from __future__ import annotations

import argparse


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (also used by tests that check docker-compose.yml against it)."""
    parser = argparse.ArgumentParser(
        prog="agent-client", description="Collect demonstrations, evaluate, and run active learning."
    )
    parser.add_subparsers(dest="command", metavar="COMMAND")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: prints help until subcommands exist."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
    return 0
