"""Simulation speed of the tasks next to their references, side by side in one run (CPU sim, one env).

    python benchmarks/task_speed.py                       # both groups below, 3 rounds
    python benchmarks/task_speed.py --groups navigation --nav-steps 500 --json
    python benchmarks/task_speed.py --groups manipulation --manip-tasks CVM-Grasp-v1 --manip-steps 30
    python benchmarks/task_speed.py --groups cameras --manip-steps 50      # the small-camera option's cost

Groups (each entry's ratio is over its group's reference, the first row):

- ``navigation``: CVM-RoomCoverage-Easy-v1 in the privileged ``state`` mode (reference) and in the
  egocentric visual mode ``depth`` (the robot's own sensors: a 128x128 depth image, the forward scan
  and the goal detection). Goal: depth >= 0.7x state.
- ``manipulation``: ManiSkill's TwoRobotPickCube-v1 (reference) and the cvm-bench manipulation tasks,
  all in ``--manip-obs-mode`` (default ``rgb``: every camera rendered by lavapipe on the CPU).
- ``cameras``: the small-camera option of the manipulation tasks on a CPU: CVM-Grasp-v1 in ``rgb`` with
  every camera (top + two wrists) at the first of ``--camera-sizes`` (reference, default 128 = the
  default size), then the smaller sizes, then the top camera alone (``robot_uids=("panda", "panda")``:
  no wrist cameras), the top camera and the left hand's (``("panda_wristcam", "panda")``), then ``state`` (no
  rendering) for scale.
- ``torch``: the batched torch simulator (``sim_backend="torch"``, ``--torch-envs`` envs on the CPU)
  against the ManiSkill CPU env of the same task: reference the ManiSkill env in ``state``, then
  ManiSkill ``depth`` (``--nav-image-size``), torch ``egocentric`` (odometry, forward scan, goal
  detection; coverage on) and torch ``depth``. Steps/s counts env steps (a torch step is N of them).
  Goals: egocentric >= 50k env-steps/s at N=1024 and >= 50x the ManiSkill env; depth 64x64 >= 20k.

Each env is built once (one fixed layout for navigation); then ``--rounds`` rounds go round-robin
over all entries, each stepping its group's step count of seeded random actions (an env resets where
an episode ends; the resets are timed too). An entry's steps/s is its best round (the least
disturbed by other load on the machine). ``torch.set_num_threads(--threads)`` (default 1, as the
coverage benchmarks measure). With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

NAV_TASK = "CVM-RoomCoverage-Easy-v1"
MANIP_REFERENCE = "TwoRobotPickCube-v1"
MANIP_TASKS = ("CVM-Grasp-v1", "CVM-Handover-v1", "CVM-TargetedHandover-v1")


def _round(env, steps: int, seed: int) -> float:
    """Env steps/s of ``steps`` random-action steps (sampled before the clock starts)."""
    import numpy as np

    if getattr(env.unwrapped, "sim_backend", None) == "torch":  # a batch that resets its own envs
        import torch

        n = env.unwrapped.num_envs
        g = torch.Generator().manual_seed(seed)
        actions = torch.randint(0, 7, (steps, n), generator=g)
        env.reset(seed=seed)
        start = time.perf_counter()
        for a in actions:
            env.step(a)
        return steps * n / (time.perf_counter() - start)

    space = env.unwrapped.single_action_space
    space.seed(seed)
    actions = [space.sample() for _ in range(steps)]
    env.reset(seed=seed)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if bool(np.any(np.asarray(terminated))) or bool(np.any(np.asarray(truncated))):
            env.reset()
    return steps / (time.perf_counter() - start)


def _entries(args) -> list[dict]:
    """(group, label, task, gym.make kwargs, steps) of every entry; each group's reference first."""
    out = []
    if "navigation" in args.groups:
        for mode in ("state", "depth"):
            out.append(dict(group="navigation", label=f"{NAV_TASK} {mode}", task=NAV_TASK, steps=args.nav_steps,
                            kwargs=dict(obs_mode=mode, layout_seed=0, image_size=args.nav_image_size)))
    if "torch" in args.groups:
        size = dict(layout_seed=0, image_size=args.nav_image_size, max_episode_steps=500)
        for mode in ("state", "depth"):
            out.append(dict(group="torch", label=f"maniskill cpu {mode}", task=NAV_TASK, steps=args.nav_steps,
                            kwargs=dict(obs_mode=mode, sim_backend="cpu", **size)))
        for mode in ("egocentric", "depth"):
            out.append(dict(group="torch", label=f"torch N={args.torch_envs} {mode}", task=NAV_TASK,
                            steps=args.torch_steps, kwargs=dict(obs_mode=mode, sim_backend="torch", device="cpu",
                                                                num_envs=args.torch_envs, **size)))
    if "cameras" in args.groups:
        for size in args.camera_sizes:
            out.append(dict(group="cameras", label=f"CVM-Grasp-v1 rgb {size}x{size}", task="CVM-Grasp-v1",
                            steps=args.manip_steps, kwargs=dict(obs_mode="rgb", camera_size=size)))
        out.append(dict(group="cameras", label=f"CVM-Grasp-v1 rgb top only {args.camera_sizes[0]}", task="CVM-Grasp-v1",
                        steps=args.manip_steps, kwargs=dict(obs_mode="rgb", camera_size=args.camera_sizes[0],
                                                            robot_uids=("panda", "panda"))))
        out.append(dict(group="cameras", label=f"CVM-Grasp-v1 rgb top + left wrist {args.camera_sizes[0]}",
                        task="CVM-Grasp-v1", steps=args.manip_steps,
                        kwargs=dict(obs_mode="rgb", camera_size=args.camera_sizes[0],
                                    robot_uids=("panda_wristcam", "panda"))))
        out.append(dict(group="cameras", label="CVM-Grasp-v1 state", task="CVM-Grasp-v1", steps=args.manip_steps,
                        kwargs=dict(obs_mode="state")))
    if "manipulation" in args.groups:
        for task in [MANIP_REFERENCE] + [t for t in args.manip_tasks if t != MANIP_REFERENCE]:
            out.append(dict(group="manipulation", label=f"{task} {args.manip_obs_mode}", task=task,
                            steps=args.manip_steps, kwargs=dict(obs_mode=args.manip_obs_mode)))
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--groups", default="navigation,manipulation",
                        help="comma-separated: navigation, manipulation, cameras, torch")
    parser.add_argument("--camera-sizes", default="128,64,32",
                        help="cameras group: comma-separated camera sizes, the first the reference")
    parser.add_argument("--nav-steps", type=int, default=300, help="steps per round of each navigation entry")
    parser.add_argument("--nav-image-size", type=int, default=128, help="the depth camera's image size")
    parser.add_argument("--manip-steps", type=int, default=20, help="steps per round of each manipulation entry")
    parser.add_argument("--manip-tasks", default=",".join(MANIP_TASKS), help="comma-separated task ids")
    parser.add_argument("--manip-obs-mode", default="rgb")
    parser.add_argument("--torch-envs", type=int, default=1024, help="envs of the torch simulator's batch")
    parser.add_argument("--torch-steps", type=int, default=30, help="batch steps per round of each torch entry")
    parser.add_argument("--rounds", type=int, default=3, help="round-robin rounds")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = parser.parse_args(argv)
    args.groups = [g for g in args.groups.split(",") if g]
    args.manip_tasks = [t for t in args.manip_tasks.split(",") if t]
    bad = sorted(set(args.groups) - {"navigation", "manipulation", "cameras", "torch"})
    if bad or not args.groups:
        raise SystemExit(f"--groups: unknown {bad or args.groups}; valid: navigation, manipulation, cameras, torch")
    try:
        args.camera_sizes = [int(v) for v in args.camera_sizes.split(",") if v]
    except ValueError:
        raise SystemExit(f"--camera-sizes: comma-separated ints, got {args.camera_sizes!r}") from None
    if not args.camera_sizes or any(not 16 <= v <= 1024 for v in args.camera_sizes):
        raise SystemExit(f"--camera-sizes: ints in [16, 1024], got {args.camera_sizes}")
    for name in ("nav_steps", "manip_steps", "rounds", "threads", "torch_envs", "torch_steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (the reference tasks)
    import torch

    import cvm_bench  # noqa: F401  (registers the cvm-bench ids)

    torch.set_num_threads(args.threads)
    entries = _entries(args)
    for e in entries:
        if e["task"] not in gym.registry:
            raise SystemExit(f"unknown task {e['task']!r}")
    envs = [gym.make(e["task"], **{"sim_backend": "cpu", "num_envs": 1, **e["kwargs"]}) for e in entries]
    best = [0.0] * len(entries)
    try:
        for r in range(args.rounds):
            for k, (e, env) in enumerate(zip(entries, envs)):
                best[k] = max(best[k], _round(env, e["steps"], seed=r))
    finally:
        for env in envs:
            env.close()
    ref = {}
    for e, b in zip(entries, best):
        ref.setdefault(e["group"], b)
    rows = [dict(group=e["group"], entry=e["label"], steps_per_s=round(b, 1 if b >= 10 else 3),
                 ratio=round(b / ref[e["group"]], 3)) for e, b in zip(entries, best)]
    print(f"{'group':13s} {'entry':36s} {'steps/s':>9s} {'ratio':>7s}")  # ratio: over the group's first row
    for row in rows:
        print(f"{row['group']:13s} {row['entry']:36s} {row['steps_per_s']:9.3g} {row['ratio']:7.2f}")
    result = dict(rounds=args.rounds, threads=args.threads, nav_steps=args.nav_steps,
                  manip_steps=args.manip_steps, rows=rows)
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
