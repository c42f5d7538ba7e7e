"""Gradient updates/s of the offline learner (SAC+BC, ``cvm_bench.offline.sac``) on image observations, per image
encoder architecture, measured side by side in one run; the ratio to NatureCNN is the figure to quote.

    python benchmarks/offline_update_speed.py                       # 64x64 rgb, batch 256, 1 thread, CPU
    python benchmarks/offline_update_speed.py --size 128 --json
    python benchmarks/offline_update_speed.py --device cuda

The batch is the bimanual tasks' (16-d actions, 50-d proprio, the top camera's rgb). Each architecture is warmed
up with one update, then timed over ``--repeats`` blocks of ``--updates`` updates, interleaved across
architectures; the best block is reported (least disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from cvm_bench.agents.networks import IMAGE_ARCHS
from cvm_bench.agents.types import EnvSpec
from cvm_bench.offline.sac import SACBC, SACConfig


def _batch(size: int, b: int, device: torch.device) -> dict:
    g = torch.Generator().manual_seed(0)
    obs = {"state": torch.randn(b, 50, generator=g),
           "rgb": torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g)}
    out = {"obs": obs, "next_obs": {k: v.clone() for k, v in obs.items()},
           "actions": torch.rand(b, 16, generator=g) * 2 - 1, "rewards": torch.randn(b, generator=g),
           "terminated": torch.zeros(b, dtype=torch.bool)}
    return {k: ({kk: vv.to(device) for kk, vv in v.items()} if isinstance(v, dict) else v.to(device))
            for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64, help="image width = height (pixels)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--updates", type=int, default=3, help="updates per timed block")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    spec = EnvSpec({"state": (50,), "rgb": (args.size, args.size, 3)}, (16,), None, 1, device, "manipulation")
    batch = _batch(args.size, args.batch, device)
    gen = torch.Generator(device=device).manual_seed(0)
    learners = {}
    for arch in IMAGE_ARCHS:
        torch.manual_seed(0)
        learners[arch] = SACBC(spec, SACConfig(image_encoder=arch, batch_size=args.batch), -torch.ones(16),
                               torch.ones(16)).to(device)
        learners[arch].update(batch, gen)  # warm-up
    best = dict.fromkeys(IMAGE_ARCHS, 0.0)
    for _ in range(args.repeats):
        for arch, m in learners.items():
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            t0 = time.perf_counter()
            for _ in range(args.updates):
                m.update(batch, gen)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            best[arch] = max(best[arch], args.updates / (time.perf_counter() - t0))
    rows = [{"arch": a, "updates_per_s": round(v, 3), "ratio_to_nature": round(v / best["nature"], 3)}
            for a, v in best.items()]
    if args.json:
        print(json.dumps({"size": args.size, "batch": args.batch, "threads": args.threads, "device": str(device),
                          "rows": rows}))
        return
    print(f"SAC+BC updates/s, {args.size}x{args.size} rgb, batch {args.batch}, {args.threads} thread(s), {device}")
    for r in rows:
        print(f"  {r['arch']:<16} {r['updates_per_s']:8.2f}   x{r['ratio_to_nature']:.2f} of nature")


if __name__ == "__main__":
    main()
