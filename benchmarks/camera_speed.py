"""Speed of the torch forward camera (cvm_bench.sim.camera.TorchCamera) next to the ManiSkill env's depth.

    python benchmarks/camera_speed.py                          # Easy, Medium, Hard; 64 and 128 px; N = 256, 1024
    python benchmarks/camera_speed.py --tiers easy --sizes 64 --envs 1024
    python benchmarks/camera_speed.py --device cuda            # the torch camera on a GPU (reference: host)

One row per (tier, N, S): the int16 mm depth observation of N random poses (random rooms, margin
0.35 m, random headings, both floors) by the torch camera (``depth_mm``, torch on ``--threads`` threads, default 1)
(and into a kept ``out=`` buffer: no fresh pages) and by the env's reference (``RoomCoverageEnv._raycast_depth``: ColumnDepth on single-floor tiers, else
PlanRaycaster.depth_image, open3d with its own threads, then ``np.rint(d * 1000)`` to int16), the best
of ``--repeats`` calls each (least disturbed by other load), their ratio, and how many pixels agree
exactly in mm and within 1 cm. (On Hard the reference casts env i's copy of the plan 100 i m up in
float32, ~8 mm resolution at i = 1000: it is its own error that grows with N there.) Layouts cycle through 64 seeds per tier (a layout pool). Timings only; the tests in
tests/sim/test_camera.py hold the values.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from cvm_bench.coverage.floorplan import FloorPlan
from cvm_bench.coverage.raycast import PlanRaycaster
from cvm_bench.sim.camera import TorchCamera
from cvm_bench.tasks.rover_sensing import ColumnDepth
from cvm_bench.tasks.rover_spec import CAMERA_FOV_DEG, CAMERA_HEIGHT

TIERS = {"easy": "1F6R-easy", "medium": "1F9R-medium", "hard": "2F18R-hard"}
FAR = 10.0


def best_of(fn, repeats: int, sync) -> tuple[float, object]:
    """Seconds of the fastest of ``repeats`` calls (after one warm-up call) and the last result."""
    out = fn()
    sync()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        sync()
        times.append(time.perf_counter() - t)
    return min(times), out


def poses(plans, rng):
    xs, ys, zs = [], [], []
    for p in plans:
        room = int(rng.choice(p.room_indices(kind=None)))
        x, y = p.sample_point(room, rng, margin=0.35)
        xs.append(x)
        ys.append(y)
        zs.append(float(p.surface_z(x, y, p.rooms[room].floor)) + CAMERA_HEIGHT)
    return np.array(xs), np.array(ys), np.array(zs), rng.uniform(-math.pi, math.pi, len(plans))


def row(tier: str, n: int, size: int, device: torch.device, repeats: int) -> dict:
    plans = [FloorPlan.generate(tier, s % 64) for s in range(n)]
    x, y, z, yaw = poses(plans, np.random.default_rng(0))
    cam = TorchCamera(plans, image_size=size, depth_far=FAR, device=device)
    rc, col = PlanRaycaster(plans), ColumnDepth(plans, size, CAMERA_FOV_DEG, FAR)

    def reference():
        d = (col(rc, x, y, z, yaw) if col.exact else
             rc.depth_image(x, y, z, yaw, width=size, height=size, hfov_deg=CAMERA_FOV_DEG, max_range=FAR))
        return np.rint(np.asarray(d, dtype=np.float32) * 1000.0).astype(np.int16)[..., None]

    args = [torch.tensor(a, device=device) for a in (x, y, z, yaw)]
    sync = (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)
    t_torch, mm = best_of(lambda: cam.depth_mm(*args), repeats, sync)
    buf = torch.empty_like(mm)
    t_out, _ = best_of(lambda: cam.depth_mm(*args, out=buf), repeats, sync)
    t_ref, ref = best_of(reference, repeats, lambda: None)
    return {"tier": tier, "N": n, "S": size, "scheme": "columns" if cam.exact else "per pixel",
            "torch_ms": 1e3 * t_torch, "out_ms": 1e3 * t_out, "ref_ms": 1e3 * t_ref, "speedup": t_ref / t_torch,
            "env_steps_per_s": n / t_torch, "mm_equal": float((mm.cpu().numpy() == ref).mean()),
            "within_1cm": float((np.abs(mm.cpu().numpy().astype(np.int64) - ref) <= 10).mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiers", default="easy,medium,hard", help="comma-separated: easy, medium, hard")
    ap.add_argument("--sizes", default="64,128", help="image sides S (comma-separated)")
    ap.add_argument("--envs", default="256,1024", help="env counts N (comma-separated)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the reference's open3d uses its own)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    print(f"torch camera on {device} ({a.threads} thread(s)) vs the env's reference (open3d, host); "
          f"best of {a.repeats}")
    print(f"{'tier':<12} {'N':>5} {'S':>4} {'scheme':<10} {'torch ms':>9} {'out= ms':>8} {'ref ms':>9} {'ref/torch':>9} "
          f"{'torch env-steps/s':>17} {'mm equal':>9} {'<= 1 cm':>8}")
    for name in a.tiers.split(","):
        for n in (int(v) for v in a.envs.split(",")):
            for size in (int(v) for v in a.sizes.split(",")):
                r = row(TIERS[name.strip()], n, size, device, a.repeats)
                print(f"{r['tier']:<12} {r['N']:>5} {r['S']:>4} {r['scheme']:<10} {r['torch_ms']:>9.2f} {r['out_ms']:>8.2f} "
                      f"{r['ref_ms']:>9.2f} {r['speedup']:>8.1f}x {r['env_steps_per_s']:>17.0f} "
                      f"{100 * r['mm_equal']:>8.3f}% {100 * r['within_1cm']:>7.3f}%", flush=True)


if __name__ == "__main__":
    main()
