"""The ``posematcher`` command line (``python -m posematcher ...``): argparse subcommands, one ``register``
function per subcommand (each adds its parser and sets ``func``).

Library ``ValueError`` / ``TypeError`` become one line on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

__all__ = ["main", "build_parser", "REGISTER"]


def _register_train(sub: argparse._SubParsersAction) -> None:
    from .train.cli import register

    register(sub)


def _register_train_summary(sub: argparse._SubParsersAction) -> None:
    from .train.cli import register_summary

    register_summary(sub)


# One entry per subcommand.
REGISTER: list[Callable[[argparse._SubParsersAction], None]] = [_register_train, _register_train_summary]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="posematcher", description="PoseMatcher: one-shot 6D object pose estimation.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for register in REGISTER:
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError) as e:
        msg = " ".join(str(e).split())
        print(f"posematcher {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
