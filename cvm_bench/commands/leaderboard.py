"""``cvm-bench leaderboard DIR``: paper-style tables (success, coverage, throughput) from run folders."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("leaderboard", help="paper-style tables (success, coverage, throughput) from run folders")
    p.add_argument("dir", nargs="+", help="results folders (searched recursively for run folders) or results "
                                          "bundles (`cvm-bench export`); several are merged")
    p.add_argument("--reference", default=None, metavar="NAME",
                   help="place the runs against the project's shipped results of suite NAME (e.g. quick): "
                        "refused when a run's config differs from the reference's in anything but the method")
    p.add_argument("--format", default="md", choices=["md", "csv", "html"])
    p.add_argument("--out", default=None, help="write the tables to this file as well")
    p.add_argument("--normalized", action="store_true",
                   help="per-task success and coverage as normalised scores (random policy = 0, scripted solver / "
                        "explorer = 100); aggregates over tasks use them in any case, where reference points exist")
    p.add_argument("--points", action="append", default=[], metavar="FILE",
                   help="normalisation reference points of your own settings (`cvm-bench normalize SUITE --out FILE`), "
                        "besides the shipped ones")
    p.add_argument("--strict", action="store_true", help="refuse corrupt run records and seeds trained under different software versions")
    p.set_defaults(func=run)


def load_groups(root, strict: bool = False, reference: str | None = None):
    """(groups, throughput files, n_errors) for ``root`` (one path or several, merged), placed against the
    shipped ``reference`` results if given; every problem is printed to stderr, by name."""
    from cvm_bench.suites import bundle, leaderboard, results

    roots = [root] if isinstance(root, (str, Path)) else list(root)
    loaded = results.LoadResult()
    for r in roots:
        one = results.load_runs(r)
        loaded.records += one.records
        loaded.errors += one.errors
        loaded.warnings += one.warnings
    root = ", ".join(map(str, roots))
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
    finished = loaded.finished
    if reference is not None:
        finished = bundle.place_against_reference(finished, bundle.load_reference(reference).finished)
    groups = results.pool(finished, strict=strict)
    for g in groups:
        if g.mixed_versions:
            print(f"warning: the seeds of {g.label!r} on {g.task} were trained under different versions: "
                  f"{g.mixed_versions} (marked in the tables; --strict refuses them)", file=sys.stderr)
    throughput = [t for r in roots if Path(r).is_dir() for t in leaderboard.load_throughput_files(r)]
    return groups, throughput, len(loaded.errors)


def run(args: argparse.Namespace) -> int:
    from cvm_bench import io
    from cvm_bench.suites import leaderboard

    groups, tp, _ = load_groups(args.dir, args.strict, args.reference)
    if not groups and not tp:
        raise ValueError(f"no finished runs under {', '.join(args.dir)}")
    from cvm_bench.suites import normalize

    points = normalize.load_points(args.points)
    text = leaderboard.render(leaderboard.build_tables(groups, tp, points, args.normalized), args.format)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        io.atomic_write_text(args.out, text)
    return 0
