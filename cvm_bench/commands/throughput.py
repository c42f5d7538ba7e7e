"""``cvm-bench throughput``: env steps/s of several methods side by side, overhead vs plain PPO (Table 4)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {v}")
    return v


def add_parser(sub) -> None:
    p = sub.add_parser("throughput", help="env steps/s of several methods side by side, overhead vs plain PPO")
    p.add_argument("--task", required=True)
    p.add_argument("--methods", required=True, help="comma-separated, e.g. ppo,cvm,rnd (ppo is added if missing)")
    p.add_argument("--steps", type=_positive_int, default=20_000, help="env steps per run (default 20000)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default 0)")
    p.add_argument("--num-envs", type=_positive_int, default=None, help="parallel envs (default: the trainer's)")
    p.add_argument("--repeats", type=_positive_int, default=1, help="round-robin repeats; the median is kept")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch CPU threads per run")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a TrainConfig field for every run (as `train --set`), e.g. --set sim_backend=torch")
    p.add_argument("--out", default=None, help="also write DIR/throughput_TASK.json (read by leaderboard/report)")
    p.add_argument("--json", action="store_true", help="print one JSON object alone on stdout (the report goes to stderr)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvm_bench import io
    from cvm_bench.commands.train import _parse_sets
    from cvm_bench.suites import leaderboard
    from cvm_bench.suites.throughput import measure

    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers, got {args.seeds!r}") from None
    if args.out:  # a bad --out fails now, not after the measurement
        Path(args.out).mkdir(parents=True, exist_ok=True)
    res = measure(args.task, [m.strip() for m in args.methods.split(",")], args.steps, seeds, args.num_envs,
                  args.repeats, args.threads, overrides=_parse_sets(args.set))
    print(leaderboard.render_md([leaderboard.throughput_table_from_json(res)]))
    if args.out:
        path = Path(args.out) / f"throughput_{args.task}.json"
        io.atomic_write_json(path, res)
        print(f"wrote {path}")
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, res)
    return 0
