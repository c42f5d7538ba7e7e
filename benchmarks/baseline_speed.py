"""Cost of every registered intrinsic reward: parameters, lines of code, compute/update throughput.

    python benchmarks/baseline_speed.py                      # N=64, T=50, state obs (D=42, 8-d actions), CPU
    python benchmarks/baseline_speed.py --image              # + 64x64 rgb (the CNN encoders)
    python benchmarks/baseline_speed.py --threads 1 --json   # one JSON object on the last line
    python benchmarks/baseline_speed.py --device cuda --num-envs 1024

A transition is one (env, step) bonus, ``T * N`` per ``compute``. Each method is warmed up
with one compute + update on a first rollout, then ``compute`` is timed over ``--repeats``
fresh rollouts (the best repeat is reported: least disturbed by other load on the machine)
and ``update`` once. Latent methods get their z from ``latent()`` / ``observe_step``, as in PPO.
"""

from __future__ import annotations

import argparse
import inspect
import json
import time

import torch

from cvm_bench.agents.intrinsic import EnvSpec, make, names
from cvm_bench.agents.types import RolloutBatch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def rollout(spec: EnvSpec, t: int, seed: int, module) -> RolloutBatch:
    g = torch.Generator(device=spec.device).manual_seed(seed)
    n, dev = spec.num_envs, spec.device

    def obs():
        out = {}
        for k, shape in spec.obs_shapes.items():
            if k == "rgb":
                out[k] = torch.randint(0, 256, (t, n, *shape), generator=g, device=dev, dtype=torch.uint8)
            else:
                out[k] = torch.randn(t, n, *shape, generator=g, device=dev)
        return out

    batch = RolloutBatch(obs(), obs(), torch.rand(t, n, *spec.action_shape, generator=g, device=dev) * 2 - 1,
                         torch.zeros(t, n, device=dev), torch.rand(t, n, generator=g, device=dev) < 0.01,
                         torch.zeros(t, n, dtype=torch.bool, device=dev), policy_version=seed)
    if module.latent_dim is not None:
        zs = []
        for step in range(t):
            zs.append(module.latent())
            module.observe_step(batch.dones[step])
        batch.latents = torch.stack(zs)
    return batch


def lines_of_code(module) -> int:
    return len(inspect.getsource(inspect.getmodule(type(module))).splitlines())


def measure(name: str, spec: EnvSpec, t: int, repeats: int) -> dict:
    m = make(name, spec)
    warm = rollout(spec, t, 0, m)
    m.compute(warm)
    m.update(warm)
    best = 0.0
    for r in range(repeats):
        batch = rollout(spec, t, r + 1, m)
        _sync(spec.device)
        t0 = time.perf_counter()
        m.compute(batch)
        _sync(spec.device)
        best = max(best, t * spec.num_envs / (time.perf_counter() - t0))
    _sync(spec.device)
    t0 = time.perf_counter()
    m.update(batch)
    _sync(spec.device)
    update_s = time.perf_counter() - t0
    return {"method": name, "params": sum(p.numel() for p in m.parameters()), "loc": lines_of_code(m),
            "compute_transitions_per_s": best, "update_s": update_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50, help="rollout length T")
    ap.add_argument("--state-dim", type=int, default=42)
    ap.add_argument("--action-dim", type=int, default=8)
    ap.add_argument("--image", action="store_true", help="add a 64x64 rgb camera")
    ap.add_argument("--methods", default="all", help="comma-separated names, or 'all'")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    obs_shapes = {"state": (args.state_dim,)}
    if args.image:
        obs_shapes["rgb"] = (64, 64, 3)
    spec = EnvSpec(obs_shapes, (args.action_dim,), None, args.num_envs, torch.device(args.device))
    methods = names() if args.methods == "all" else args.methods.split(",")
    rows = [measure(name, spec, args.steps, args.repeats) for name in methods]
    print(f"N={args.num_envs} T={args.steps} obs={obs_shapes} device={args.device} threads={torch.get_num_threads()}")
    print(f"{'method':10s} {'params':>10s} {'LoC':>5s} {'compute tr/s':>13s} {'update s':>9s}")
    for r in rows:
        print(f"{r['method']:10s} {r['params']:10d} {r['loc']:5d} {r['compute_transitions_per_s']:13.0f} "
              f"{r['update_s']:9.3f}")
    if args.json:
        print(json.dumps({"num_envs": args.num_envs, "steps": args.steps, "device": args.device, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
