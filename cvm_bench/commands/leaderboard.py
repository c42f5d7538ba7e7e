"""``cvm-bench leaderboard DIR``: paper-style tables (success, coverage, throughput) from run folders."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("leaderboard", help="paper-style tables (success, coverage, throughput) from run folders")
    p.add_argument("dir", help="a results folder (searched recursively for run folders)")
    p.add_argument("--format", default="md", choices=["md", "csv", "html"])
    p.add_argument("--out", default=None, help="write the tables to this file as well")
    p.add_argument("--strict", action="store_true", help="exit 1 when a run record is corrupt")
    p.set_defaults(func=run)


def load_groups(root: str, strict: bool = False):
    """(groups, throughput files, n_errors) for ``root``; every problem is printed to stderr, by name."""
    from cvm_bench.suites import leaderboard, results

    loaded = results.load_runs(root)
    for e in loaded.errors:
        print(f"warning: skipped a corrupt run record: {e}", file=sys.stderr)
    for e in loaded.warnings:
        print(f"warning: {e} (the run's learning curves are left out)", file=sys.stderr)
    if loaded.unfinished:
        print(f"note: {len(loaded.unfinished)} unfinished run(s) under {root} are not in the tables",
              file=sys.stderr)
    if strict and (loaded.errors or loaded.warnings):
        raise ValueError(f"{len(loaded.errors) + len(loaded.warnings)} corrupt run record(s) under {root} "
                         f"(see warnings above)")
    groups = results.pool(loaded.finished)
    return groups, leaderboard.load_throughput_files(root), len(loaded.errors)


def run(args: argparse.Namespace) -> int:
    from cvm_bench import io
    from cvm_bench.suites import leaderboard

    groups, tp, _ = load_groups(args.dir, args.strict)
    if not groups and not tp:
        raise ValueError(f"no finished runs under {args.dir}")
    text = leaderboard.render(leaderboard.build_tables(groups, tp), args.format)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        io.atomic_write_text(args.out, text)
    return 0
