"""``cvm-bench coverage-map RUN_DIR``: the fog-of-war map of a run's evaluation episode as a PNG (and GIF)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("coverage-map", help="fog-of-war map of a run's evaluation episode (every floor)")
    p.add_argument("run_dir", help="one run folder (with eval/episode_XXX.json)")
    p.add_argument("--out", default=None, help="PNG path (default: RUN_DIR/coverage_map_XXX.png)")
    p.add_argument("--episode", type=int, default=None, help="episode number (default: the first one)")
    p.add_argument("--gif", action="store_true", help="also write the reveal as an animated GIF next to the PNG")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
