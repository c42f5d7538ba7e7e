"""The ``cvm-bench`` command line.

Each subcommand lives in its own module, which exposes
``add_parser(subparsers)`` (registering the subcommand, with ``func=run``) and
``run(args) -> int``. Add a module name to ``COMMAND_MODULES`` to add a command.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMAND_MODULES = [
    "cvm_bench.doctor",
    "cvm_bench.solve",
    "cvm_bench.suites.commands",
    "cvm_bench.train",
]


def build_parser() -> argparse.ArgumentParser:
    from cvm_bench import __version__

    parser = argparse.ArgumentParser(
        prog="cvm-bench",
        description="ManiSkill 3 benchmark suite for embodied exploration (CVM and baselines).",
    )
    parser.add_argument("--version", action="version", version=f"cvm-bench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # unknown command/option: usage + exit 2 (argparse)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except ValueError as e:  # bad input: a clear message (traceback with CVM_BENCH_DEBUG=1)
        if os.environ.get("CVM_BENCH_DEBUG"):
            raise
        print(f"cvm-bench {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
