"""``cvm-bench run SUITE``: every (task, method, seed) run of a suite, resumable, locally or on Ray."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(sub) -> None:
    from importlib import resources

    names = sorted(f.name[:-5] for f in (resources.files("cvm_bench.suites") / "builtin").iterdir()
                   if f.name.endswith(".toml"))  # what suites.builtin_suites lists, without importing the runner
    p = sub.add_parser("run", help="run a benchmark suite (tasks x methods x seeds), resumable")
    p.add_argument("suite", help=f"a built-in suite ({', '.join(names)}) or a suite .toml file")
    p.add_argument("--out", default=None, help="results folder (default: runs/SUITE_NAME)")
    p.add_argument("--ray", default=None, metavar="auto|local|ADDRESS",
                   help="run on Ray: 'auto' (the running cluster, else a new local Ray), 'local' (always a "
                        "new local Ray) or a cluster address")
    p.add_argument("--max-parallel", type=int, default=None,
                   help="runs at once (default: one per GPU, else CPU cores // --threads; on Ray: as many as fit)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (and Ray CPUs) per run")
    p.add_argument("--gpus-per-run", type=float, default=None,
                   help="Ray only: GPUs each run reserves (default: 1 when the cluster has GPUs, else 0)")
    p.add_argument("--steps", type=int, default=None, help="override the suite's env steps per run")
    p.add_argument("--dry-run", action="store_true",
                   help="validate every run's config, list the runs and their state, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="run a GPU-sized suite on the CPU sim anyway")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvm_bench.suites import runner, suite

    s = suite.load_suite(args.suite, steps=args.steps)
    out = Path(args.out) if args.out else Path("runs") / s.name
    summary = runner.run_suite(s, out, ray_address=args.ray, max_parallel=args.max_parallel,
                               threads=args.threads, dry_run=args.dry_run, progress=not args.no_progress,
                               gpus_per_run=args.gpus_per_run, force=args.force)
    print(json.dumps(summary))
    return 0 if not summary.get("failed") else 1
