"""Env-steps/s of room coverage alone (numpy reference vs torch), and its share of a CPU navigation step.

Part 1, coverage alone: ``reveal_and_scan`` (the per-step call of the room-coverage task:
fog-of-war reveal plus a 32-ray depth scan) at N = 1, 64, 512, 4096 envs for every backend of
``make_coverage``: the numpy/open3d reference (``device=None``) and the torch path (``device="cpu"``
with torch and open3d on one thread; ``device="cuda"`` too when a GPU is present), each with and
without the C kernels of ``cvm_bench.coverage.native`` ("+C": ``NativeCoverage`` for the reference;
the same cells, bit for bit), side by side in one run. The plans
are a pool of 64 generated layouts (env i gets layout i % 64); every call gets new random
poses, as a moving robot would. Reported: env-steps/s = N * calls / seconds, where seconds are
this process's CPU time on the host paths (process_time: on a shared, busy machine, waiting for
a core does not count; one thread, so CPU time is the time a free core would take) and wall
time with a synchronize on CUDA.

Part 2, the share of a full CPU navigation step: every room-coverage task next to ManiSkill's
PickCube-v1 in this one process (one env each, state observations, random actions, a reset
when an episode ends), interleaved in blocks so that ratios are measured side by side on the
same (shared) machine; the coverage share is the time in the task's ``_update_coverage``
over the whole step time.

    python benchmarks/coverage_speed.py [--calls 20] [--envs 1,64,512,4096] [--nav-steps 2000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

TIERS = ("CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1")


class _Timed:
    """One CPU env (state obs, random actions) with a stopwatch on its coverage update."""

    def __init__(self, task: str, seed: int):
        import gymnasium as gym
        import mani_skill.envs  # noqa: F401  (registers PickCube-v1)

        import cvm_bench.tasks  # noqa: F401  (registers the CVM-* tasks)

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


def _threads(n: int) -> None:
    """torch on n threads; open3d (the reference's raycaster, imported on its first cast) reads OMP_NUM_THREADS."""
    torch.set_num_threads(n)
    os.environ["OMP_NUM_THREADS"] = str(n)


def coverage_alone(envs: list[int], calls: int, tier: str, seed: int, only=None) -> list[dict]:
    """Rows {impl, device, num_envs, env_steps_per_s, ms_per_call} for every N and implementation
    (only: a set of (impl, device) pairs to measure, e.g. {("torch", "cuda")}; None: all)."""
    from cvm_bench.coverage import FloorPlan, make_coverage, native

    pool = [FloorPlan.generate(tier, s) for s in range(64)]
    # (name, device, torch.compile, C kernels): "+C" rows use cvm_bench.coverage.native (same cells)
    impls = [("numpy+C", None, False, True), ("numpy", None, False, False), ("torch+C", "cpu", False, True),
             ("torch", "cpu", False, False), ("torch+compile", "cpu", True, False)]
    impls += [("torch", "cuda", False, False)] if torch.cuda.is_available() else []
    if only is not None:
        impls = [i for i in impls if (i[0], i[1] or "host") in only]
    rows = []
    for n in envs:
        plans = [pool[i % len(pool)] for i in range(n)]
        rng = np.random.default_rng(seed)
        rooms = [[int(rng.choice(p.room_indices())) for p in plans] for _ in range(calls + 1)]
        poses = []
        for k in range(calls + 1):
            xy = np.array([p.sample_point(r, rng) for p, r in zip(plans, rooms[k])])
            fl = np.array([p.rooms[r].floor for p, r in zip(plans, rooms[k])])
            poses.append((xy[:, 0], xy[:, 1], rng.uniform(-np.pi, np.pi, n), fl))
        for impl, device, compiled, kernels in impls:
            if kernels and native.load() is None:
                print(f"coverage alone  N={n:5d}  {impl:13s} skipped: the C kernels are not available", flush=True)
                continue
            cov = make_coverage(plans, device=device, compile=compiled, native=kernels)
            args = poses if device is None else [tuple(torch.as_tensor(v, device=device) for v in p) for p in poses]
            t0 = time.perf_counter()
            cov.reveal_and_scan(*args[0])  # builds scenes / tables (and compiles)
            first_s = time.perf_counter() - t0
            if device == "cuda":
                torch.cuda.synchronize()
            clock = time.perf_counter if device == "cuda" else time.process_time
            t0 = clock()
            for k in range(1, calls + 1):
                cov.reveal_and_scan(*args[k])
            if device == "cuda":
                torch.cuda.synchronize()
            dt = clock() - t0
            rows.append({"impl": impl, "device": device or "host", "num_envs": n, "tier": tier,
                         "env_steps_per_s": n * calls / dt, "ms_per_call": 1e3 * dt / calls, "first_call_s": first_s})
            print(f"coverage alone  {tier}  N={n:5d}  {impl:13s} {device or 'host':4s}  "
                  f"{rows[-1]['env_steps_per_s']:11.0f} env-steps/s  {rows[-1]['ms_per_call']:8.2f} ms/call  "
                  f"(first call {first_s:.1f} s)", flush=True)
            del cov
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=20, help="reveal_and_scan calls per (N, implementation)")
    p.add_argument("--envs", default="1,64,512,4096", help="comma-separated numbers of envs ('' skips part 1)")
    p.add_argument("--tier", default="1F6R-easy")
    p.add_argument("--threads", type=int, default=1, help="CPU threads of torch and open3d")
    p.add_argument("--nav-steps", type=int, default=2000, help="steps per task of part 2 (0: skip it)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = p.parse_args()
    _threads(args.threads)
    alone = coverage_alone([int(v) for v in args.envs.split(",") if v.strip()], args.calls, args.tier, args.seed)
    by = {(r["num_envs"], r["impl"], r["device"]): r["env_steps_per_s"] for r in alone}
    for n in sorted({r["num_envs"] for r in alone}):
        ref = by[(n, "numpy", "host")]
        ratios = ", ".join(f"{impl} {dev} x{v / ref:.2f}" for (m, impl, dev), v in by.items()
                           if m == n and (impl, dev) != ("numpy", "host"))
        print(f"N={n:5d}  vs numpy (no C kernels): {ratios}")
    rows = []
    if args.nav_steps > 0:
        rows = measure_all(("PickCube-v1", *TIERS), args.nav_steps, args.seed)
        ref = rows[0]["steps_per_s"]
        for r in rows:
            r["vs_pickcube"] = r["steps_per_s"] / ref
            print(f"{r['task']:28s} {r['steps_per_s']:8.1f} steps/s  x{r['vs_pickcube']:.2f} PickCube  "
                  f"coverage (reveal + scan) {100 * r['coverage_share']:5.1f}% of step time")
    if args.json:
        print(json.dumps({"coverage_alone": alone, "rows": rows, "numpy": np.__version__, "torch": torch.__version__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
