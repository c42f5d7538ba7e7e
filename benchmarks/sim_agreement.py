"""The scripted explorer on both room-coverage backends, episode by episode: success and final coverage.

    python benchmarks/sim_agreement.py                          # 20 episodes per tier (seeds 0..19)
    python benchmarks/sim_agreement.py --tiers Easy --episodes 5 --json

Each episode is played by the explorer (``cvm_bench.tasks.solutions.explorer``) from the same seed on the
ManiSkill CPU env and on the torch simulator (one env on the CPU): the same plan, start and goal (the
shared sampler), each backend's own motion. Printed per tier: success rate and mean final coverage on
each, and their differences (the issue's target: within 2% absolute over 20 episodes), plus the wall time
per episode of each. With ``--json`` the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

TIERS = {"Easy": "CVM-RoomCoverage-Easy-v1", "Medium": "CVM-RoomCoverage-Medium-v1",
         "Hard": "CVM-RoomCoverage-Hard-v1"}


def play(task: str, backend: str, seeds: list[int]) -> dict:
    import gymnasium as gym

    from cvm_bench.tasks.solutions.explorer import solve_episode

    extra = {"device": "cpu", "auto_reset": False} if backend == "torch" else {}
    env = gym.make(task, obs_mode="state", sim_backend=backend, control_mode="se2_discrete", **extra)
    out = []
    t0 = time.perf_counter()
    try:
        for s in seeds:
            out.append(solve_episode(env, s))
    finally:
        env.close()
    return {"success": [bool(r["success"]) for r in out], "coverage": [float(r["coverage"]) for r in out],
            "seconds_per_episode": (time.perf_counter() - t0) / len(seeds)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiers", default="Easy,Medium,Hard", help="comma-separated: Easy, Medium, Hard")
    p.add_argument("--episodes", type=int, default=20, help="episodes per tier (seeds 0..episodes-1)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = p.parse_args(argv)
    tiers = [t for t in args.tiers.split(",") if t]
    bad = [t for t in tiers if t not in TIERS]
    if bad or not tiers or args.episodes < 1:
        p.error(f"--tiers: unknown {bad or tiers} (valid: {', '.join(TIERS)}); --episodes must be >= 1")
    os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    import torch

    import cvm_bench  # noqa: F401  (registers the ids)

    torch.set_num_threads(1)
    seeds = list(range(args.episodes))
    rows = {}
    print(f"{'tier':7s} {'backend':8s} {'success':>8s} {'coverage':>9s} {'s/episode':>10s}")
    for tier in tiers:
        res = {b: play(TIERS[tier], b, seeds) for b in ("cpu", "torch")}
        for b, r in res.items():
            r["success_rate"] = sum(r["success"]) / len(seeds)
            r["mean_coverage"] = sum(r["coverage"]) / len(seeds)
            print(f"{tier:7s} {b:8s} {r['success_rate']:8.1%} {r['mean_coverage']:9.2%} {r['seconds_per_episode']:10.1f}")
        diff = {"success": res["torch"]["success_rate"] - res["cpu"]["success_rate"],
                "coverage": res["torch"]["mean_coverage"] - res["cpu"]["mean_coverage"]}
        print(f"{tier:7s} {'torch-cpu':8s} {diff['success']:+8.1%} {diff['coverage']:+9.2%}")
        rows[tier] = {"maniskill": res["cpu"], "torch": res["torch"], "difference": diff}
    result = {"episodes": args.episodes, "tiers": rows}
    if args.json:
        print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
