"""``cvm-bench normalize SUITE``: measure the reference points of normalised scores for every task of a suite."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("normalize", help="measure normalised-score reference points (random policy = 0, scripted "
                                         "solver / explorer = 100) for every task of a suite")
    p.add_argument("suite", help="a built-in suite name (e.g. quick, paper-cpu) or a suite TOML file")
    p.add_argument("--episodes", type=int, default=20, help="episodes per policy and task (default 20)")
    p.add_argument("--tasks", default=None, help="comma-separated: only these tasks of the suite")
    p.add_argument("--out", default="normalization.json",
                   help="points file to write (entries of the same setting are replaced; default normalization.json); "
                        "pass it to `cvm-bench leaderboard --points FILE`")
    p.add_argument("--json", action="store_true", help="print the measured entries as one JSON object alone on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from cvm_bench.suites import normalize
    from cvm_bench.suites.suite import load_suite

    if args.episodes < 1:
        raise ValueError(f"--episodes must be an int >= 1, got {args.episodes}")
    from pathlib import Path

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)  # a bad --out fails now, not after the measurement
    suite = load_suite(args.suite)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None
    torch.set_num_threads(1)
    entries = normalize.measure_suite(suite, args.episodes, tasks, progress=True, source=args.suite)
    normalize.merge_into(args.out, entries)
    print(f"wrote {len(entries)} setting(s) to {args.out}", file=sys.stderr)
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, {"entries": entries})
    return 0
