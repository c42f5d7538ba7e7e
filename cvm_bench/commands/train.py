"""``cvm-bench train``: one PPO run (plain or with an intrinsic reward) into a run directory.

    cvm-bench train --task T --method M --seed S --steps K [--num-envs N] [--out DIR] [--resume] [--reward-free]

Hyperparameters come from the task's preset (``cvm_bench.agents.config``); ``--set key=value``
overrides any ``TrainConfig`` field (values parsed as JSON, else kept as strings).
The last line of stdout is the ``final.json`` content as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("train", help="train PPO (+ an intrinsic reward) on a task; writes a run directory")
    p.add_argument("--task", required=True, help="task id, e.g. PushCube-v1 or CVM-RoomCoverage-Easy-v1")
    p.add_argument("--method", default="ppo", help="ppo (plain PPO) or an intrinsic reward name (cvm, rnd, ...)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, required=True, help="total environment steps (summed over envs)")
    p.add_argument("--num-envs", type=int, default=None, help="parallel envs (default: 1 on CPU sim, 512 on GPU sim)")
    p.add_argument("--out", default=None, help="run directory (default: runs/{task}__{method}__{seed}__{time})")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its newest checkpoint")
    p.add_argument("--reward-free", action="store_true", help="ignore the extrinsic reward (ext_coef = 0)")
    p.add_argument("--regime", choices=("online", "offline"), default="online",
                   help="online: PPO (default); offline: SAC+BC on --dataset, --steps counts gradient updates")
    p.add_argument("--dataset", default=None, help="offline regime: a dataset directory written by `cvm-bench collect`")
    p.add_argument("--checkpoint-every", type=int, default=None, help="iterations between checkpoints (0: ~4 per run)")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation (0 disables)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any TrainConfig field, e.g. --set num_steps=64 --set env_kwargs='{\"reward_mode\":\"dense\"}'")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _parse_sets(items: list[str]) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def build_config(args: argparse.Namespace):
    import torch

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.envs import check_task
    from cvm_bench.agents.ppo import check_method

    check_task(args.task)
    check_method(args.method)
    d = {"task": args.task, "method": args.method, "seed": args.seed, "total_steps": args.steps}
    if args.num_envs is not None:
        d["num_envs"] = args.num_envs
    if args.reward_free:
        d["reward_free"] = True
    if args.checkpoint_every is not None:
        d["checkpoint_every"] = args.checkpoint_every
    if args.eval_episodes is not None:
        d["eval_episodes"] = args.eval_episodes
    d.update(_parse_sets(args.set))
    if "num_envs" not in d:
        gpu = d.get("sim_backend", "auto") in ("gpu", "cuda", "physx_cuda") or (
            d.get("sim_backend", "auto") == "auto" and torch.cuda.is_available())
        d["num_envs"] = 512 if gpu else 1
    try:
        return TrainConfig.from_dict(d)
    except TypeError as e:
    if getattr(args, "regime", "online") == "offline" or getattr(args, "dataset", None):
        from cvm_bench.offline.train import offline_defaults  # the dataset decides obs mode and env kwargs

        if args.regime != "offline" or not args.dataset:
            raise ValueError("--dataset goes with --regime offline, and --regime offline needs --dataset DIR")
        defaults = offline_defaults(args.dataset)
        if defaults["task"] != args.task:
            raise ValueError(f"--task {args.task} but dataset {args.dataset} is of {defaults['task']}")
        d.update(regime="offline", dataset=str(args.dataset), obs_mode=defaults["obs_mode"], env_kwargs=defaults["env_kwargs"])
        raise ValueError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.rundir import train

    out = args.out
    if out is None:
        if args.resume:
            raise ValueError("--resume needs --out DIR (the run directory to continue)")
        out = Path("runs") / f"{args.task}__{args.method}__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    out = Path(out)
    if args.resume and (out / "config.json").exists():
        # the stored configuration is the run's truth; flags given now must agree with it
        stored = json.loads((out / "config.json").read_text())
        fields = set(TrainConfig.field_names())
        cfg = TrainConfig.from_dict({k: v for k, v in stored.items() if k in fields})
        given = build_config(args)
        if given.config_hash() != cfg.config_hash():
            diff = sorted(k for k in fields if getattr(given, k) != getattr(cfg, k))
            raise ValueError(f"--resume: the flags differ from the run's config.json in: {', '.join(diff)}")
    else:
        cfg = build_config(args)
    final = train(cfg, out, resume=args.resume, progress=not args.no_progress)
    print(f"run directory: {out}")
    print(json.dumps(final))
    return 0
