"""Per-call cost of the coverage package alone (no simulator): reveal, scan and both in one cast.

For each tier and number of envs N, N generated plans (seeds 0..N-1), sensors at random free
points of random rooms with random headings (a new pose every call, like a moving robot);
reports microseconds of CPU time (process_time: all threads of this process, so waiting for
a busy shared CPU does not count) per call and per env, and the share of it spent inside
open3d's cast_rays. All rows are measured in one process, one after the other, so their
ratios are comparable; absolute numbers depend on the machine.

    python benchmarks/coverage_speed_unit.py [--calls 200] [--envs 1,16,64] [--cell-size 0.05] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cvm_bench.coverage import TIERS, FloorPlan, make_coverage


def poses(plans, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, N, 4) x, y, yaw, floor at random rooms of each plan."""
    out = np.zeros((count, len(plans), 4))
    for i, p in enumerate(plans):
        rooms = p.room_indices()
        for k in range(count):
            r = int(rng.choice(rooms))
            out[k, i, :2] = p.sample_point(r, rng)
            out[k, i, 2] = rng.uniform(-np.pi, np.pi)
            out[k, i, 3] = p.rooms[r].floor
    return out


def measure(tier: str, n: int, calls: int, cell_size: float, seed: int) -> dict:
    plans = [FloorPlan.generate(tier, s) for s in range(n)]
    cov = make_coverage(plans, cell_size=cell_size)  # the host reference, with its C kernels when they build
    pts = poses(plans, calls, np.random.default_rng(seed))
    fl = pts[..., 3].astype(np.int64)
    cov.reveal(pts[0, :, 0], pts[0, :, 1], pts[0, :, 2], fl[0])  # builds scenes and tables
    ray_time = [0.0]
    cast = cov.raycaster.cast

    def timed_cast(*a, **k):
        t0 = time.process_time()
        out = cast(*a, **k)
        ray_time[0] += time.process_time() - t0
        return out

    cov.raycaster.cast = timed_cast
    row = {"tier": tier, "num_envs": n, "cell_size": cell_size}
    for name, fn in (
        ("reveal", lambda k: cov.reveal(pts[k, :, 0], pts[k, :, 1], pts[k, :, 2], fl[k])),
        ("scan", lambda k: cov.scan(pts[k, :, 0], pts[k, :, 1], pts[k, :, 2], fl[k], num_rays=32)),
        ("reveal_and_scan", lambda k: cov.reveal_and_scan(pts[k, :, 0], pts[k, :, 1], pts[k, :, 2], fl[k],
                                                          num_rays=32)),
    ):
        cov.reset()
        ray_time[0] = 0.0
        t0 = time.process_time()
        for k in range(calls):
            fn(k)
        wall = time.process_time() - t0
        row[f"{name}_us"] = 1e6 * wall / calls
        row[f"{name}_us_per_env"] = 1e6 * wall / calls / n
        row[f"{name}_cast_share"] = ray_time[0] / wall
    row["coverage_after"] = float(cov.fraction.mean())
    return row


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--envs", default="1,16,64", help="comma-separated numbers of envs")
    p.add_argument("--cell-size", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = p.parse_args()
    rows = []
    for tier in TIERS:
        for n in (int(v) for v in args.envs.split(",")):
            r = measure(tier, n, args.calls, args.cell_size, args.seed)
            rows.append(r)
            print(f"{tier:12s} N={n:4d}  reveal {r['reveal_us']:8.0f} us ({r['reveal_us_per_env']:6.0f}/env, "
                  f"cast {100 * r['reveal_cast_share']:4.0f}%)  scan {r['scan_us']:7.0f} us  "
                  f"reveal+scan {r['reveal_and_scan_us']:8.0f} us", flush=True)
    if args.json:
        print(json.dumps({"rows": rows, "calls": args.calls, "numpy": np.__version__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
