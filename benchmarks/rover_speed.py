"""Control steps of the rover's motion on the CPU: the torch model (RoverDynamics.step) against its C kernel
(cvm_bench.sim.rover_native.native_step), side by side.

Per tier and N (default 1, 64, 1024, 8192 envs): env i gets layout i % L of L generated layouts (``--layouts``),
starts at a random point of a random room (every floor), and every call gets new random commands (uniform
in the drives' limits, as a policy's would be), so the bodies spread over free space, walls, corners, slabs
and ramps. The two paths step two copies of the same envs in alternating blocks, so that both are measured on
the same (shared, maybe busy) machine at the same time. Time is this process's CPU time (process_time) with
torch on one thread: waiting for a core does not count, so on a busy machine it is the time a free core would
take. Reported: ms per control step, us per env-step, env-steps/s of each path, and the speed-up.

    python benchmarks/rover_speed.py [--tiers 1F6R-easy,1F9R-medium,2F18R-hard] [--envs 1,64,1024,8192]
                                     [--seconds 1.0] [--layouts 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.sim.rover_dynamics import RoverDynamics
from cvm_bench.sim.rover_native import load, native_step
from cvm_bench.tasks.rover_spec import MAX_ANGULAR, MAX_LINEAR


def _envs(plans: list[FloorPlan], n: int, seed: int):
    """Two RoverDynamics of the same n envs (layouts cycling through plans), placed at the same random starts."""
    rng = np.random.default_rng(seed)
    envs = [plans[i % len(plans)] for i in range(n)]
    start = []
    for p in plans:  # a pool of starts per layout: sampling one per env would dominate the setup at 8192
        rooms = p.room_indices(kind=None)
        pts = []
        for _ in range(64):
            r = int(rng.choice(rooms))
            pts.append((*p.sample_point(r, rng, margin=0.05), p.rooms[r].floor))
        start.append(pts)
    rows = np.array([start[i % len(plans)][int(rng.integers(64))] for i in range(n)], np.float64)
    yaw = torch.from_numpy(rng.uniform(-np.pi, np.pi, n).astype(np.float32))
    pair = []
    for _ in range(2):
        d = RoverDynamics(envs)
        d.place(torch.arange(n), torch.from_numpy(rows[:, 0]).float(), torch.from_numpy(rows[:, 1]).float(), yaw,
                torch.from_numpy(rows[:, 2]).long())
        pair.append(d)
    return pair


def _measure(n: int, plans: list[FloorPlan], seconds: float, seed: int) -> dict:
    slow, fast = _envs(plans, n, seed)
    g = torch.Generator().manual_seed(seed)
    scale = torch.tensor([MAX_LINEAR, MAX_ANGULAR])

    def cmds(k):
        return [(torch.rand(n, 2, generator=g) * 2 - 1) * scale for _ in range(k)]

    def run(fn, dyn, block):
        t0 = time.process_time()
        for c in block:
            fn(dyn, c)
        return time.process_time() - t0

    def torch_step(d, c):
        d.step(c)

    def c_step(d, c):
        if not native_step(d, c):
            raise RuntimeError("the C kernel is not available here")

    run(torch_step, slow, cmds(1))  # warm up both (the kernel binds its tables on the first call)
    run(c_step, fast, cmds(1))
    spent = {"torch": 0.0, "c": 0.0}
    calls = {"torch": 0, "c": 0}
    while spent["torch"] < seconds or calls["torch"] < 2:
        spent["torch"] += run(torch_step, slow, cmds(1))
        calls["torch"] += 1
        # then the kernel for about as long (it is ~100x faster: many calls per block)
        k = 1 if not calls["c"] else max(1, min(200, round(spent["torch"] / calls["torch"] / (spent["c"] / calls["c"]))))
        spent["c"] += run(c_step, fast, cmds(k))
        calls["c"] += k
    out = {"envs": n}
    for name in ("torch", "c"):
        s = spent[name] / calls[name]
        out[name] = {"calls": calls[name], "ms_per_step": 1e3 * s, "us_per_env_step": 1e6 * s / n,
                     "env_steps_per_s": n / s}
    out["speedup"] = out["torch"]["ms_per_step"] / out["c"]["ms_per_step"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiers", default="1F6R-easy,1F9R-medium,2F18R-hard")
    ap.add_argument("--envs", default="1,64,1024,8192")
    ap.add_argument("--seconds", type=float, default=1.0, help="CPU seconds of torch steps per measurement (at least)")
    ap.add_argument("--layouts", type=int, default=4)
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of a table")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if load() is None:
        raise SystemExit("the C kernel is not available (no C compiler, or CVM_BENCH_NATIVE=0)")
    results = []
    for tier in args.tiers.split(","):
        plans = [FloorPlan.generate(tier, s) for s in range(args.layouts)]
        for n in (int(v) for v in args.envs.split(",")):
            r = _measure(n, plans, args.seconds, seed=n)
            r["tier"] = tier
            results.append(r)
            if not args.json:
                t, c = r["torch"], r["c"]
                print(f"{tier:12s} N={n:5d}  torch {t['ms_per_step']:9.2f} ms/step ({t['us_per_env_step']:8.1f} us/env-step,"
                      f" {t['env_steps_per_s']:9.0f} env-steps/s)   C {c['ms_per_step']:8.3f} ms/step "
                      f"({c['us_per_env_step']:6.2f} us/env-step, {c['env_steps_per_s']:9.0f} env-steps/s)   "
                      f"x{r['speedup']:.0f}", flush=True)
    if args.json:
        print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
