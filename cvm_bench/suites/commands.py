"""Benchmark subcommands: ``run``, ``leaderboard``, ``report``, ``coverage-map``, ``throughput``.

``add_parser(sub)`` registers all of them (``cvm_bench.cli`` calls it once);
heavy imports happen inside each command so ``cvm-bench --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run a benchmark suite (tasks x methods x seeds), resumable")
    p.add_argument("suite", help="a built-in suite (quick, paper, ablations, unsupervised) or a suite .toml file")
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
    p.add_argument("--dry-run", action="store_true", help="list the runs and their state, run nothing")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="run a GPU-sized suite on the CPU sim anyway")
    p.set_defaults(func=run_suite_cmd)

    p = sub.add_parser("leaderboard", help="paper-style tables (success, coverage, throughput) from run folders")
    p.add_argument("dir", help="a results folder (searched recursively for run folders)")
    p.add_argument("--format", default="md", choices=["md", "csv", "html"])
    p.add_argument("--out", default=None, help="write the tables to this file as well")
    p.add_argument("--strict", action="store_true", help="exit 1 when a run record is corrupt")
    p.set_defaults(func=leaderboard_cmd)

    p = sub.add_parser("report", help="one static HTML page: leaderboard, learning curves, coverage maps")
    p.add_argument("dir", help="a results folder (searched recursively for run folders)")
    p.add_argument("--out", default=None, help="report folder (default: DIR/report)")
    p.set_defaults(func=report_cmd)

    p = sub.add_parser("coverage-map", help="fog-of-war map of a run's evaluation episode (every floor)")
    p.add_argument("run_dir", help="one run folder (with eval/episode_XXX.json)")
    p.add_argument("--out", default=None, help="PNG path (default: RUN_DIR/coverage_map_XXX.png)")
    p.add_argument("--episode", type=int, default=None, help="episode number (default: the first one)")
    p.add_argument("--gif", action="store_true", help="also write the reveal as an animated GIF next to the PNG")
    p.set_defaults(func=coverage_map_cmd)

    from cvm_bench.suites import throughput

    throughput.add_parser(sub)


def _load_groups(root: str, strict: bool = False):
    """(groups, throughput files, n_errors) for ``root``; problems are printed to stderr."""
    from cvm_bench.suites import leaderboard, results

    loaded = results.load_runs(root)
    for e in loaded.errors:
        print(f"warning: skipped a corrupt run record: {e}", file=sys.stderr)
    if loaded.unfinished:
        print(f"note: {len(loaded.unfinished)} unfinished run(s) under {root} are not in the tables",
              file=sys.stderr)
    if strict and loaded.errors:
        raise ValueError(f"{len(loaded.errors)} corrupt run record(s) under {root} (see warnings above)")
    groups = results.pool(loaded.finished)
    return groups, leaderboard.load_throughput_files(root), len(loaded.errors)


def leaderboard_cmd(args: argparse.Namespace) -> int:
    from cvm_bench.suites import leaderboard

    groups, tp, _ = _load_groups(args.dir, args.strict)
    if not groups and not tp:
        raise ValueError(f"no finished runs under {args.dir}")
    text = leaderboard.render(leaderboard.build_tables(groups, tp), args.format)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


def run_suite_cmd(args: argparse.Namespace) -> int:
    from cvm_bench.suites import suite

    s = suite.load_suite(args.suite, steps=args.steps)
    from cvm_bench.suites import runner

    out = Path(args.out) if args.out else Path("runs") / s.name
    summary = runner.run_suite(s, out, ray_address=args.ray, max_parallel=args.max_parallel,
                               threads=args.threads, dry_run=args.dry_run, progress=not args.no_progress,
                               gpus_per_run=args.gpus_per_run, force=args.force)
    print(json.dumps(summary))
    return 0 if not summary.get("failed") else 1


def report_cmd(args: argparse.Namespace) -> int:
    from cvm_bench.suites import report

    info = report.write_report(args.dir, args.out)
    for note in info.errors:
        print(f"warning: {note}", file=sys.stderr)
    print(f"wrote {info.index} ({info.tables} tables, {len(info.plots)} plots, {len(info.maps)} coverage maps)")
    return 0


def coverage_map_cmd(args: argparse.Namespace) -> int:
    from cvm_bench.suites import maps

    path, record = maps.load_episode(args.run_dir, args.episode)
    episode = int(path.stem.split("_")[1])
    out = Path(args.out) if args.out else Path(args.run_dir) / f"coverage_map_{episode:03d}.png"
    if out.suffix.lower() != ".png":
        raise ValueError(f"--out must be a .png path, got {out}")
    maps.write_map(record, out)
    msg = f"wrote {out}"
    if args.gif:
        gif = maps.write_gif(record, out.with_suffix(".gif"))
        msg += f" and {gif}"
    cov = record.get("coverage")
    print(msg + (f" (episode {episode}, coverage {100 * cov:.1f}%)" if isinstance(cov, (int, float)) else ""))
    return 0
