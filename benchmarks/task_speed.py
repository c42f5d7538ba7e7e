"""Simulation speed of the manipulation tasks next to ManiSkill's TwoRobotPickCube-v1, in one run.

    python benchmarks/task_speed.py                       # state obs, CPU sim, one env, 3 rounds x 300 steps
    python benchmarks/task_speed.py --steps 500 --rounds 5 --json
    python benchmarks/task_speed.py --tasks CVM-Grasp-v1 --obs-mode rgb --steps 50

Each task's env is built once; then ``--rounds`` rounds go round-robin over the tasks, each stepping
``--steps`` random actions (seeded; the env resets where an episode ends, the resets are timed too).
A task's steps/s is its best round (least disturbed by other load on the machine); ``ratio`` is
that over TwoRobotPickCube-v1's best round. With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

REFERENCE = "TwoRobotPickCube-v1"
TASKS = ("CVM-Grasp-v1", "CVM-Handover-v1", "CVM-TargetedHandover-v1")


def _round(env, steps: int, seed: int) -> float:
    """Steps/s of ``steps`` random-action steps (numpy sampling excluded from nothing: it is cheap)."""
    import numpy as np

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


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated task ids")
    parser.add_argument("--steps", type=int, default=300, help="steps per round and task")
    parser.add_argument("--rounds", type=int, default=3, help="round-robin rounds")
    parser.add_argument("--obs-mode", default="state")
    parser.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        raise SystemExit(f"--steps and --rounds must be >= 1, got {args.steps}, {args.rounds}")
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401

    import cvm_bench  # noqa: F401

    tasks = [REFERENCE] + [t for t in args.tasks.split(",") if t and t != REFERENCE]
    for t in tasks:
        if t not in gym.registry:
            raise SystemExit(f"unknown task {t!r}; try {', '.join(TASKS)}")
    envs = {t: gym.make(t, obs_mode=args.obs_mode, sim_backend="cpu") for t in tasks}
    best = {t: 0.0 for t in tasks}
    for r in range(args.rounds):
        for t in tasks:
            best[t] = max(best[t], _round(envs[t], args.steps, seed=r))
    for env in envs.values():
        env.close()
    result = {
        "obs_mode": args.obs_mode,
        "steps": args.steps,
        "rounds": args.rounds,
        "steps_per_s": {t: round(v, 1) for t, v in best.items()},
        "ratio_vs_" + REFERENCE: {t: round(best[t] / best[REFERENCE], 3) for t in tasks if t != REFERENCE},
    }
    print(f"{'task':28s} {'steps/s':>9s} {'ratio':>7s}")
    for t in tasks:
        print(f"{t:28s} {best[t]:9.1f} {best[t] / best[REFERENCE]:7.2f}")
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
