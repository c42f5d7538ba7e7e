"""Steps/s of the room-coverage tasks next to ManiSkill's PickCube-v1, and the share of step time in coverage.

Runs every env in this one process on the CPU sim (one env each, state observations, random
actions, a reset when an episode ends), interleaved in blocks so that the ratios are measured
side by side on the same (shared) machine. The coverage share is the time spent in the task's
``_update_coverage`` (one batched raycast for the fog-of-war reveal and the state's depth scan,
then marking the map) over the whole step time.

    python benchmarks/coverage_speed.py --steps 2000 [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import cvm_bench  # noqa: F401  (registers the CVM-* tasks)

TIERS = ("CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1")


class _Timed:
    """One CPU env (state obs, random actions) with a stopwatch on its coverage update."""

    def __init__(self, task: str, seed: int):
        self.task = task
        self.env = gym.make(task, num_envs=1, obs_mode="state", sim_backend="cpu", render_backend="cpu")
        self.coverage_s = 0.0
        self.wall_s = 0.0
        self.steps = 0
        base = self.env.unwrapped
        fn = getattr(base, "_update_coverage", None)
        if fn is not None:
            def timed(*a, **k):
                t0 = time.perf_counter()
                out = fn(*a, **k)
                self.coverage_s += time.perf_counter() - t0
                return out

            base._update_coverage = timed
        self.env.action_space.seed(seed)
        self.env.reset(seed=seed)
        self.run(20)  # warm-up
        self.coverage_s = self.wall_s = 0.0
        self.steps = 0

    def run(self, steps: int) -> None:
        env = self.env
        actions = [env.action_space.sample() for _ in range(steps)]
        t0 = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if bool(term.any()) or bool(trunc.any()):
                env.reset()
        self.wall_s += time.perf_counter() - t0
        self.steps += steps

    def row(self) -> dict:
        return {"task": self.task, "steps": self.steps, "steps_per_s": self.steps / self.wall_s,
                "coverage_share": self.coverage_s / self.wall_s}


def measure_all(tasks, steps: int, seed: int, rounds: int = 10) -> list[dict]:
    """Interleave the envs in ``rounds`` blocks of steps / rounds each, so that load changes on a
    shared machine hit every env alike; return one row per task."""
    envs = [_Timed(t, seed) for t in tasks]
    for _ in range(rounds):
        for e in envs:
            e.run(max(1, steps // rounds))
    rows = [e.row() for e in envs]
    for e in envs:
        e.env.close()
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = p.parse_args()
    rows = measure_all(("PickCube-v1", *TIERS), args.steps, args.seed)
    ref = rows[0]["steps_per_s"]
    for r in rows:
        r["vs_pickcube"] = r["steps_per_s"] / ref
        print(f"{r['task']:28s} {r['steps_per_s']:8.1f} steps/s  x{r['vs_pickcube']:.2f} PickCube  "
              f"coverage (reveal + scan) {100 * r['coverage_share']:5.1f}% of step time")
    if args.json:
        print(json.dumps({"rows": rows, "steps": args.steps, "numpy": np.__version__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
