"""Every GPU check of the project in one short run (GPU time is scarce: the default sizes fit ~8 minutes).

    python benchmarks/gpu_check.py [--out DIR] [--parts tests,sim,coverage,train]
    python benchmarks/gpu_check.py --cpu        # the same script on the CPU sim, tiny sizes: checks the script

Parts (each one's failure is recorded and the next one runs):

1. ``tests``: ``python -m pytest -m gpu`` (the GPU-only tests), pass/fail counts and the failures' tail.
2. ``sim``: GPU-sim env steps/s (``physx_cuda``, state observations, random actions sampled on the
   host once per step, one synchronize at the end) side by side in one process: CVM-Grasp-v1 and
   CVM-Handover-v1 vs ManiSkill's TwoRobotPickCube-v1 at 1024 envs; CVM-RoomCoverage-Easy-v1 vs
   PickCube-v1 at 1024 and 4096 envs.
3. ``coverage``: room coverage alone (``reveal_and_scan`` of ``make_coverage``) on the torch CUDA path at
   N = 512 and 4096 (benchmarks/coverage_speed.py's measurement), beside the CPU torch path + C kernels.
4. ``train``: PPO vs PPO+CVM training env-steps/s at 512 envs on CVM-RoomCoverage-Easy-v1
   (``cvm-bench throughput``: overhead of CVM over plain PPO, Table 4).
5. ``torchsim``: the batched torch simulator (``sim_backend="torch"``) on CUDA: env-steps/s of
   CVM-RoomCoverage-Easy-v1 with egocentric vector observations and coverage at N = 4096 and 65,536
   (goal: >= 1M at 65,536), with 64x64 depth at N = 4096, and PPO / PPO+CVM training env-steps/s at
   N = 4096. Imports neither SAPIEN nor ManiSkill: ``--parts tests,torchsim`` runs on a GPU machine
   with torch and gymnasium alone (the ``tests`` part then collects ``tests/sim`` only).

The summary goes to stdout and, as JSON, to ``DIR/gpu_check.json`` (default: ``$OUT`` when set, else
the current directory). ``--cpu`` runs parts 2-4 on the CPU sim with one env and a few steps, and
part 1 as ``--collect-only`` (the GPU tests skip on a CPU machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _has_sapien() -> bool:
    import importlib.util

    return importlib.util.find_spec("sapien") is not None and importlib.util.find_spec("mani_skill") is not None


def run_tests(cpu: bool, timeout: float) -> dict:
    cmd = [sys.executable, "-m", "pytest", "-m", "gpu", "-q", "-p", "no:cacheprovider"]
    if not _has_sapien():  # a torch-only GPU machine: the torch simulator's GPU tests
        cmd.append("tests/sim")
    cmd += ["--collect-only"] if cpu else ["-x", "--tb=short"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    tail = (res.stdout + res.stderr).strip().splitlines()[-25:]
    return {"returncode": res.returncode, "seconds": time.perf_counter() - t0, "tail": tail, "ok": res.returncode == 0}


def sim_speed(task: str, num_envs: int, steps: int, backend: str) -> dict:
    """Env steps/s of ``task`` (state obs, random actions) over ``steps`` steps after 5 warm-up steps."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (PickCube-v1, TwoRobotPickCube-v1)
    import torch

    import cvm_bench.tasks  # noqa: F401

    render = {"render_backend": "cpu"} if backend == "cpu" else {}
    env = gym.make(task, num_envs=num_envs, obs_mode="state", sim_backend=backend, **render)
    try:
        env.action_space.seed(0)
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        actions = [env.action_space.sample() for _ in range(steps)]
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for a in actions:  # GPU sim: no env is reset (a finished one steps on at the same cost); the CPU
            # sim's single env is reset where its episode ends
            _, _, term, trunc, _ = env.step(a)
            if backend == "cpu" and bool((term | trunc).any()):
                env.reset()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
    finally:
        env.close()
    return {"task": task, "num_envs": num_envs, "steps": steps, "env_steps_per_s": num_envs * steps / dt}


def sim_part(cpu: bool) -> list[dict]:
    backend = "cpu" if cpu else "physx_cuda"
    big, huge, steps = (1, 1, 3) if cpu else (1024, 4096, 100)
    groups = [("TwoRobotPickCube-v1", ["CVM-Grasp-v1", "CVM-Handover-v1"], [big]),
              ("PickCube-v1", ["CVM-RoomCoverage-Easy-v1"], sorted({big, huge}))]
    rows = []
    for ref, tasks, sizes in groups:
        for n in sizes:
            ref_row = sim_speed(ref, n, steps, backend)
            rows.append(dict(ref_row, reference=ref, vs_reference=1.0))
            for t in tasks:
                try:
                    r = sim_speed(t, n, steps, backend)
                    rows.append(dict(r, reference=ref, vs_reference=r["env_steps_per_s"] / ref_row["env_steps_per_s"]))
                except Exception as e:  # noqa: BLE001  (recorded; the next task still runs)
                    rows.append({"task": t, "num_envs": n, "error": f"{type(e).__name__}: {e}"})
            for r in rows[-len(tasks) - 1:]:
                print(f"sim  {r['task']:28s} N={n:5d}  " + (f"{r['env_steps_per_s']:11.0f} env-steps/s  "
                      f"x{r['vs_reference']:.2f} {ref}" if "error" not in r else f"FAILED: {r['error']}"), flush=True)
    return rows


def coverage_part(cpu: bool) -> list[dict]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from coverage_speed import coverage_alone  # benchmarks/coverage_speed.py's measurement

    only = {("torch+C", "cpu")} | (set() if cpu else {("torch", "cuda")})
    return coverage_alone([4] if cpu else [512, 4096], 2 if cpu else 10, "1F6R-easy", 0, only=only)


def train_part(cpu: bool) -> dict:
    from cvm_bench.suites.throughput import measure

    n, steps = (1, 64) if cpu else (512, 512 * 64)
    res = measure("CVM-RoomCoverage-Easy-v1", ["ppo", "cvm"], steps, num_envs=n, progress=False,
                  overrides={"sim_backend": "cpu"} if cpu else None)
    for m, r in res["methods"].items():
        print(f"train  {m:4s} N={n}  {r['steps_per_s']:10.0f} env-steps/s  overhead vs ppo {r['overhead_pct']:.1f}%",
              flush=True)
    return res


def torchsim_part(cpu: bool) -> dict:
    """The torch simulator on CUDA (the CPU with --cpu, tiny sizes): env alone, then training."""
    import gymnasium as gym
    import torch

    import cvm_bench  # noqa: F401  (registers the ids; the torch path imports no SAPIEN)
    from cvm_bench.suites.throughput import measure

    device = "cpu" if cpu else "cuda"
    task = "CVM-RoomCoverage-Easy-v1"
    sizes = [("egocentric", 8), ("egocentric", 16), ("depth", 8)] if cpu else [
        ("egocentric", 4096), ("egocentric", 65536), ("depth", 4096)]
    steps = 3 if cpu else 50
    rows = []
    for mode, n in sizes:
        try:
            env = gym.make(task, num_envs=n, sim_backend="torch", device=device, obs_mode=mode, image_size=64,
                           layout_seed=0, max_episode_steps=500)
            env.reset(seed=0)
            acts = torch.randint(0, 7, (steps + 5, n), device=device)
            for a in acts[:5]:
                env.step(a)
            if device == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for a in acts[5:]:
                env.step(a)
            if device == "cuda":
                torch.cuda.synchronize()
            sps = n * steps / (time.perf_counter() - t0)
            mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else 0.0
            rows.append({"obs_mode": mode, "num_envs": n, "env_steps_per_s": sps, "max_gpu_mem_gib": mem})
            print(f"torchsim  {mode:10s} N={n:6d}  {sps:12.0f} env-steps/s  peak {mem:.1f} GiB", flush=True)
            del env
        except Exception as e:  # noqa: BLE001  (recorded; the next size still runs)
            rows.append({"obs_mode": mode, "num_envs": n, "error": f"{type(e).__name__}: {e}"})
            print(f"torchsim  {mode} N={n} FAILED: {type(e).__name__}: {e}", flush=True)
    n, train_steps = (8, 8 * 64) if cpu else (4096, 4096 * 64 * 3)
    train = measure(task, ["ppo", "cvm"], train_steps, num_envs=n, progress=False,
                    overrides={"sim_backend": "torch", "device": device, "obs_mode": "egocentric",
                               "env_kwargs": {"layout_seed": 0, "max_episode_steps": 500}})
    for m, r in train["methods"].items():
        print(f"torchsim train {m:4s} N={n}  {r['steps_per_s']:10.0f} env-steps/s  overhead vs ppo "
              f"{r['overhead_pct']:.1f}%", flush=True)
    return {"env": rows, "train": train}


def _failed(result) -> bool:
    """A part's result holds an error (a part's own, or one row's of the sim / torchsim parts)."""
    if isinstance(result, list):
        rows = result
    elif isinstance(result, dict):
        rows = [result, *result.get("env", [])]
    else:
        rows = [result]
    return any(isinstance(r, dict) and "error" in r for r in rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="tests,sim,coverage,train,torchsim",
                   help="comma-separated: tests, sim, coverage, train, torchsim")
    p.add_argument("--out", default=os.environ.get("OUT", "."), help="folder of gpu_check.json")
    p.add_argument("--cpu", action="store_true", help="CPU sim, tiny sizes: a check of this script")
    p.add_argument("--test-timeout", type=float, default=240.0, help="seconds for the GPU tests")
    args = p.parse_args()
    parts = [s.strip() for s in args.parts.split(",") if s.strip()]
    valid = ("tests", "sim", "coverage", "train", "torchsim")
    bad = [s for s in parts if s not in valid]
    if bad or not parts:
        p.error(f"unknown part(s) {bad or parts}; valid parts: {', '.join(valid)}")
    import torch

    if not args.cpu and not torch.cuda.is_available():
        p.error("no CUDA device is visible to torch; run on a GPU machine, or pass --cpu to check the script")
    summary: dict = {"cpu": args.cpu, "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"}
    funcs = {"tests": lambda: run_tests(args.cpu, args.test_timeout), "sim": lambda: sim_part(args.cpu),
             "coverage": lambda: coverage_part(args.cpu), "train": lambda: train_part(args.cpu),
             "torchsim": lambda: torchsim_part(args.cpu)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for part in parts:
        t0 = time.perf_counter()
        try:
            summary[part] = funcs[part]()
        except Exception as e:  # noqa: BLE001  (recorded; the next part still runs)
            summary[part] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]}
            print(f"{part} FAILED: {type(e).__name__}: {e}", flush=True)
        summary[f"{part}_seconds"] = time.perf_counter() - t0
        (out / "gpu_check.json").write_text(json.dumps(summary, indent=1))  # after every part: a kill keeps the rest
    if "tests" in summary:
        t = summary["tests"]
        print("tests  " + ("passed" if t.get("ok") else "FAILED") + "\n  " + "\n  ".join(t.get("tail", [])[-5:]))
    failed = [k for k in parts if _failed(summary[k])]
    ok = not failed and summary.get("tests", {"ok": True}).get("ok", False)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
