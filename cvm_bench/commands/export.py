"""``cvm-bench export DIR``: every finished run of a results folder as one JSON bundle, to share and merge."""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("export", help="every finished run of a results folder as one JSON file (a results bundle "
                                      "the leaderboard and report read like the folder)")
    p.add_argument("dir", help="a results folder (searched recursively for run folders)")
    p.add_argument("--out", default=None, help="write the bundle here instead of to stdout (a name ending .gz: "
                                               "gzip-compressed, which the leaderboard and report read as well)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvm_bench import io
    from cvm_bench.suites.bundle import export

    if not Path(args.dir).is_dir():
        raise ValueError(f"{args.dir} is not a results folder (export reads run folders; a bundle is one already)")
    data = export(args.dir)
    for e in data["errors"]:
        print(f"warning: left out a corrupt run record: {e}", file=sys.stderr)
    if not data["runs"]:
        raise ValueError(f"no finished runs under {args.dir}")
    text = json.dumps(data, sort_keys=True) + "\n"
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        if args.out.endswith(".gz"):  # mtime 0: the same runs give the same bytes
            io.atomic_write_bytes(args.out, gzip.compress(text.encode("utf-8"), compresslevel=9, mtime=0))
        else:
            io.atomic_write_text(args.out, text)
        print(f"wrote {len(data['runs'])} run(s) to {args.out}", file=sys.stderr)
    else:
        sys.stdout.write(text)
    return 0
