"""The ``cvm-bench`` command line: one module per verb, listed here by name.

Each module exposes ``add_parser(subparsers)`` (registering its verb with ``func=run``)
and ``run(args) -> int``. A new verb is one module plus its import and its entry in
``COMMANDS``. Modules import only the standard library at import time: the heavy
imports (torch, ManiSkill, SAPIEN) happen inside ``run``, so ``cvm-bench --help``
answers at once.

Errors (``cvm_bench.errors``), each one line ``cvm-bench VERB: error: ...``: a ``ValueError`` (bad
input) exits 2; a ``CorruptFileError`` (a damaged or inconsistent file: names it and what is wrong)
and any other ``OSError`` (unwritable or missing path, read-only filesystem, full disk) exit 1;
a ``DivergenceError`` (non-finite training quantities) exits 4; Ctrl-C exits 130.
``CVM_BENCH_DEBUG=1`` shows the traceback instead.

``--json`` (every verb that has it): stdout holds one JSON object and nothing else (``emit_json``);
the human-readable report goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from cvm_bench.commands import (
    collect,
    coverage_map,
    doctor,
    export,
    leaderboard,
    normalize,
    report,
    run,
    solve,
    throughput,
    train,
)

COMMANDS = (doctor, solve, collect, train, run, leaderboard, export, normalize, report, coverage_map, throughput)


def build_parser() -> argparse.ArgumentParser:
    from cvm_bench import __version__

    parser = argparse.ArgumentParser(
        prog="cvm-bench",
        description="ManiSkill 3 benchmark suite for embodied exploration (CVM and baselines).",
    )
    parser.add_argument("--version", action="version", version=f"cvm-bench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in COMMANDS:
        module.add_parser(sub)
    return parser


def emit_json(args: argparse.Namespace, obj) -> None:
    """A verb's ``--json`` result: one JSON object, alone on stdout (``main`` sends everything else to stderr)."""
    import json

    print(json.dumps(obj), file=getattr(args, "json_stream", sys.stdout), flush=True)


def os_error_message(e: OSError) -> str:
    """One line for an OSError: what failed and on which path (``[Errno 28] ...: 'runs/x'``)."""
    what = e.strerror or type(e).__name__
    paths = [p for p in (e.filename, e.filename2) if p is not None]
    where = " -> ".join(repr(os.fsdecode(p)) for p in paths)
    return f"{what}: {where}" if where else (str(e) or what)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # unknown command/option: usage + exit 2 (argparse)
    debug = bool(os.environ.get("CVM_BENCH_DEBUG"))
    from cvm_bench.errors import INTERRUPTED_EXIT
    from cvm_bench.process import install_sigint_handler, interrupted

    install_sigint_handler()  # a Ctrl-C swallowed inside a destructor still stops the verb
    try:
        rc = _dispatch(args, debug)
    except Exception:  # after a Ctrl-C, whatever broke (e.g. a binding's interrupted argument conversion) broke by it
        if debug or not interrupted():
            raise
        rc = 1
    if rc != INTERRUPTED_EXIT and interrupted():
        print("interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT
    return rc


def _dispatch(args, debug: bool) -> int:
    """Run the verb; its exit code, each kind of error as one line (see the CLI contract)."""
    from cvm_bench.errors import DIVERGED_EXIT, INTERRUPTED_EXIT, CorruptFileError, DivergenceError
    from cvm_bench.process import interrupted

    try:
        if getattr(args, "json", False):  # stdout holds the one JSON object alone; the human report goes to stderr
            args.json_stream = sys.stdout
            with contextlib.redirect_stdout(sys.stderr):
                rc = int(args.func(args) or 0)
        else:
            rc = int(args.func(args) or 0)
        if interrupted():  # the verb finished, but a Ctrl-C came and was swallowed on the way: not a success
            raise KeyboardInterrupt
        return rc
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return INTERRUPTED_EXIT
    except DivergenceError as e:
        if debug:
            raise
        print(f"cvm-bench {args.command}: error: {e}", file=sys.stderr)
        return DIVERGED_EXIT
    except CorruptFileError as e:
        if debug:
            raise
        print(f"cvm-bench {args.command}: error: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # bad input: a clear message
        if debug:
            raise
        print(f"cvm-bench {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the filesystem said no: one line, no traceback
        if debug:
            raise
        print(f"cvm-bench {args.command}: error: {os_error_message(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
