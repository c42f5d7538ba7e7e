"""``cvm-bench report DIR``: one static HTML page with the leaderboard, learning curves and coverage maps."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("report", help="one static HTML page: leaderboard, learning curves, coverage maps")
    p.add_argument("dir", help="a results folder (searched recursively for run folders)")
    p.add_argument("--out", default=None, help="report folder (default: DIR/report)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvm_bench.suites import report

    info = report.write_report(args.dir, args.out)
    for note in info.errors:
        print(f"warning: {note}", file=sys.stderr)
    print(f"wrote {info.index} ({info.tables} tables, {len(info.plots)} plots, {len(info.maps)} coverage maps)")
    if info.viewer is not None:
        print(f"wrote {info.viewer} (coverage-map viewer, self-contained, {info.viewer_bytes / 2**20:.1f} MB)")
    return 0
