"""Throughput of ``CVMBonus.scan``: transitions/s for N envs, dim 32, per_env and shared.

    python benchmarks/bonus_speed.py                    # N in {1, 64, 1024}, float32, CPU
    python benchmarks/bonus_speed.py --threads 1 --json
    python benchmarks/bonus_speed.py --device cuda      # same table on a GPU
    python benchmarks/bonus_speed.py --long 1000000     # also: finite after 1e6 steps (N=1)

A transition is one (env, step) bonus: ``T * N`` per scan. Each configuration is
warmed up once, then timed over ``--repeats`` scans of ``--steps`` steps; the best
repeat is reported (least disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from cvm_bench.agents.intrinsic.covariance import CVMBonus


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_scan(n: int, dim: int, share: str, steps: int, repeats: int, device: torch.device, dtype) -> float:
    """Best transitions/s over ``repeats`` scans of U: (steps, n, dim)."""
    g = torch.Generator(device=device).manual_seed(0)
    u = torch.randn(steps, n, dim, device=device, dtype=dtype, generator=g) * 0.1
    cvm = CVMBonus(dim, num_envs=n, share=share, device=device, dtype=dtype)
    cvm.scan(u[: min(steps, 8)])  # warm-up (allocations, kernels)
    best = 0.0
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        cvm.scan(u)
        _sync(device)
        best = max(best, steps * n / (time.perf_counter() - t0))
    return best


def long_run(steps: int, dim: int, device: torch.device, dtype) -> dict:
    """Scan ``steps`` steps of one env with scales from 1e-4 to 1e6; report whether all stayed finite."""
    cvm = CVMBonus(dim, num_envs=1, device=device, dtype=dtype, validate=False)
    g = torch.Generator(device=device).manual_seed(1)
    chunk, finite, done, t0 = 10_000, True, 0, time.perf_counter()
    while done < steps:
        k = min(chunk, steps - done)
        scale = 10.0 ** ((done // chunk) % 11 - 4)
        b = cvm.scan(torch.randn(k, 1, dim, device=device, dtype=dtype, generator=g) * scale)
        finite &= bool(torch.isfinite(b).all())
        done += k
    finite &= bool(torch.isfinite(cvm.logdet()).all())
    return {"steps": done, "finite": finite, "seconds": round(time.perf_counter() - t0, 1)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", default="1,64,1024", help="comma-separated N values")
    p.add_argument("--dim", type=int, default=32)
    p.add_argument("--steps", type=int, default=0, help="T per scan (default: so that T*N ~ 64k, 64..2048)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave torch's default)")
    p.add_argument("--long", type=int, default=0, help="also run a finiteness check over this many steps")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    rows = []
    for n in (int(x) for x in args.envs.split(",")):
        steps = args.steps or max(64, min(2048, 65536 // n))
        for share in ("per_env", "shared"):
            tps = time_scan(n, args.dim, share, steps, args.repeats, device, dtype)
            rows.append({"num_envs": n, "share": share, "steps": steps, "transitions_per_s": round(tps)})
            print(f"N={n:5d} {share:8s} T={steps:5d}  {tps:14,.0f} transitions/s", flush=True)
    out = {
        "device": str(device),
        "dtype": args.dtype,
        "dim": args.dim,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "results": rows,
    }
    if args.long:
        out["long"] = long_run(args.long, args.dim, device, dtype)
        print(f"long run: {out['long']}")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
