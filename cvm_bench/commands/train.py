"""``cvm-bench train``: one training run (PPO online, SAC+BC offline; plain or with a bonus) into a run directory.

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
    p = sub.add_parser("train", help="train PPO (offline: SAC+BC), plain or + an intrinsic reward, on a task; writes a run directory")
    p.add_argument("--task", required=True, help="task id, e.g. PushCube-v1 or CVM-RoomCoverage-Easy-v1")
    p.add_argument("--method", default="ppo",
                   help="ppo (plain PPO; offline: sac+bc, plain SAC+BC) or an intrinsic reward name (cvm, rnd, ...)")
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
    """``KEY=VALUE`` items -> {key: value}; a value is JSON when it parses, else kept as a string.

    A value meant as JSON (starting with ``{``, ``[`` or ``"``, or for a dict/list field) that does not
    parse is refused as malformed, naming the key; types are checked by ``TrainConfig``.
    """
    from cvm_bench.agents.config import TrainConfig

    types = {f: str(t) for f, t in TrainConfig.__annotations__.items()}
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = (x.strip() for x in item.split("=", 1))
        if key not in types:
            raise ValueError(f"--set {key}: unknown TrainConfig key; valid keys: {', '.join(types)}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError as e:
            if (value[:1] and value[:1] in "{[\"") or any(t in types[key] for t in ("dict", "list")):
                raise ValueError(f"--set {key}: malformed JSON {value!r} ({e.msg} at column {e.colno})") from None
            out[key] = value
    return out


def build_config(args: argparse.Namespace):
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.agents.envs import check_task
    from cvm_bench.devices import auto_uses_cuda
    from cvm_bench.training import check_method

    sets = _parse_sets(args.set)
    if sets.get("sim_backend") == "torch":  # the torch simulator's tasks: no ManiSkill registry to load
        from cvm_bench.sim import task_class

        task_class(args.task)
    else:
        check_task(args.task)
    check_method(args.method, getattr(args, "regime", "online"))
    d = {"task": args.task, "method": args.method, "seed": args.seed, "total_steps": args.steps}
    if args.num_envs is not None:
        d["num_envs"] = args.num_envs
    if args.reward_free:
        d["reward_free"] = True
    if getattr(args, "regime", "online") == "offline" or getattr(args, "dataset", None):
        from cvm_bench.offline.train import offline_defaults  # the dataset decides obs mode and env kwargs

        if args.regime != "offline" or not args.dataset:
            raise ValueError("--dataset goes with --regime offline, and --regime offline needs --dataset DIR")
        defaults = offline_defaults(args.dataset)
        if defaults["task"] != args.task:
            raise ValueError(f"--task {args.task} but dataset {args.dataset} is of {defaults['task']}")
        d.update(regime="offline", dataset=str(args.dataset), obs_mode=defaults["obs_mode"], env_kwargs=defaults["env_kwargs"])
    if args.checkpoint_every is not None:
        d["checkpoint_every"] = args.checkpoint_every
    if args.eval_episodes is not None:
        d["eval_episodes"] = args.eval_episodes
    d.update(sets)
    if "num_envs" not in d:
        gpu = d.get("sim_backend", "auto") in ("gpu", "cuda", "physx_cuda") or (
            d.get("sim_backend", "auto") == "auto" and auto_uses_cuda())
        d["num_envs"] = 512 if gpu else 1
    return TrainConfig.from_dict(d)


def _stored_config(out: Path):
    """The TrainConfig of an existing run directory's config.json; ValueError naming the file."""
    from cvm_bench.agents.config import TrainConfig

    path = out / "config.json"
    try:
        stored = json.loads(path.read_text())
        if not isinstance(stored, dict):
            raise ValueError(f"holds a JSON {type(stored).__name__}, not an object")
        fields = set(TrainConfig.field_names())
        return TrainConfig.from_dict({k: v for k, v in stored.items() if k in fields})
    except json.JSONDecodeError as e:
        raise ValueError(f"--resume: {path} is not valid JSON ({e.msg} at line {e.lineno})") from None
    except ValueError as e:
        raise ValueError(f"--resume: {path}: {e}") from None


def run(args: argparse.Namespace) -> int:
    from cvm_bench.agents.config import check_kwargs
    from cvm_bench.suites.runner import LOCK_NAME, acquire_run_lock
    from cvm_bench.training import train

    out = args.out
    if out is None:
        if args.resume:
            raise ValueError("--resume needs --out DIR (the run directory to continue)")
        out = Path("runs") / f"{args.task}__{args.method}__{args.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run directory")
    if args.resume and (out / "config.json").exists():
        # the stored configuration is the run's truth; flags given now must agree with it
        cfg = _stored_config(out)
        diff = cfg.differences(build_config(args).to_dict())
        if diff:
            raise ValueError(f"--resume: the flags differ from {out / 'config.json'} in: {', '.join(diff)}")
    else:
        cfg = build_config(args)
    check_kwargs(cfg)  # method_kwargs / env_kwargs names and types, before any env is built
    out.mkdir(parents=True, exist_ok=True)
    lock = acquire_run_lock(out)  # the same lock as the suite runner's workers: one trainer per run folder
    if lock is None:
        raise ValueError(f"{out}: another process is training this run (lock {out / LOCK_NAME} is held)")
    try:
        final = train(cfg, out, resume=args.resume, progress=not args.no_progress)
    finally:
        lock.close()
    print(f"run directory: {out}")
    print(json.dumps(final))
    return 0
