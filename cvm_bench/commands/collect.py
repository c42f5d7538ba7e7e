"""``cvm-bench collect``: roll out a task's scripted solver into an offline demonstration dataset.

    cvm-bench collect TASK [--episodes N] [--out DIR] [--seed S] [--action-noise X]
                      [--obs-mode state|rgb|depth|rgbd|egocentric] [--env-kwargs JSON] [--only-successes] [--json]

Defaults: the paper's dataset sizes (navigation 150/170/200 per tier, manipulation
100/150/200 per task) and ``$CVM_BENCH_CACHE/datasets/<task>__<obs>__noise<X>__seed<S>``.
Writes ManiSkill's trajectory format (``trajectories.h5`` + ``.json``) and ``card.json``
(task, solver, seeds, success rate, size); re-running continues after the episodes already
written. On CPU use ``state`` (or one small camera via ``--env-kwargs``) for manipulation:
rendering its 3 cameras at 128x128 runs at about 3 env steps/s. The last line of stdout
is the card as one JSON object when ``--json`` is given.
"""

from __future__ import annotations

import argparse
import json


def add_parser(sub) -> None:
    p = sub.add_parser("collect", help="roll out a task's scripted solver into an offline dataset (ManiSkill .h5/.json)")
    p.add_argument("task", help="task id with a registered solver, e.g. CVM-Grasp-v1")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default: the paper's count for the task)")
    p.add_argument("--out", default=None, help="dataset directory (default: under $CVM_BENCH_CACHE/datasets)")
    p.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed + i")
    p.add_argument("--action-noise", type=float, default=0.0,
                   help="action noise in [0, 1] for diversity: Gaussian std as a fraction of half the action "
                        "range (continuous), or the probability of a uniform action (discrete); default 0")
    p.add_argument("--obs-mode", default="state",
                   help="state (default), rgb, depth or rgbd; egocentric with --sim-backend torch")
    p.add_argument("--env-kwargs", default="{}", help='extra gym.make kwargs as JSON, e.g. \'{"max_episode_steps": 300}\'')
    p.add_argument("--sim-backend", choices=("cpu", "torch"), default=None,
                   help="cpu: ManiSkill's CPU sim (default); torch: the batched torch simulator (room coverage)")
    p.add_argument("--only-successes", action="store_true",
                   help="keep only the demos the solver succeeded in: tries seeds seed, seed + 1, ... until --episodes "
                        "are kept; the card reports tried / kept and the failed seeds")
    p.add_argument("--json", action="store_true", help="print the dataset card as one JSON object alone on stdout (the report goes to stderr)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cvm_bench.offline.datasets import collect, default_dataset_dir

    try:
        env_kwargs = json.loads(args.env_kwargs)
    except json.JSONDecodeError as e:
        raise ValueError(f"--env-kwargs: malformed JSON {args.env_kwargs!r} ({e.msg})") from None
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}")
    if args.sim_backend is not None:
        env_kwargs["sim_backend"] = args.sim_backend
    card = collect(args.task, episodes=args.episodes, out_dir=args.out, seed=args.seed,
                   action_noise=args.action_noise, obs_mode=args.obs_mode, env_kwargs=env_kwargs,
                   progress=not (args.no_progress or args.json), only_successes=args.only_successes)
    out = args.out or default_dataset_dir(args.task, args.obs_mode, args.action_noise, args.seed, env_kwargs,
                                          args.only_successes)
    kept = f" (kept {card['kept']} of {card['tried']} tries)" if card.get("only_successes") else ""
    print(f"{card['task']}: {card['episodes']} episodes{kept}, {card['transitions']} transitions, "
          f"solver success {card['success_rate']:.2f}, {card['size_mb']:.2f} MB")
    print(f"dataset: {out}")
    if args.json:
        from cvm_bench.commands import emit_json

        emit_json(args, card)
    return 0
