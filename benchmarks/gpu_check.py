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

A sound first contact with a GPU machine that may have torch and nothing else:

- ``tests`` collects the GPU tests' ids, then runs each one in its own pytest process with its own timeout
  (``--test-timeout``, default 120 s), never stopping at a failure (no ``-x``);
- every row (a test, a measurement) is in its own try and is written as it completes, to ``gpu_check.json``
  and ``gpu_check.junit.xml`` (a kill keeps what finished);
- every speed is timed over at least 3 iterations (``--repeats``), the first discarded, the median kept;
- ``torchsim`` needs torch alone (bonus, coverage, the torch simulator and PPO / PPO+CVM on it) and fits in
  under 5 minutes; ``sim`` and ``train`` (ManiSkill's GPU sim) run only where ``physx_cuda`` can start
  (SAPIEN and its PhysX GPU library present: ``cvm-bench doctor`` says how to stage it), and are skipped by name
  otherwise.

The summary goes to stdout and, as JSON, to ``DIR/gpu_check.json`` (default: ``$OUT`` when set, else
the current directory). ``--cpu`` runs the same script on the CPU with tiny sizes (parts 2-4 on the CPU sim with
one env, the GPU tests collected, not run: they skip without a GPU); CI runs it so.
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


def _collect_gpu_tests() -> list[str]:
    cmd = [sys.executable, "-m", "pytest", "-m", "gpu", "--collect-only", "-q", "-p", "no:cacheprovider"]
    if not _has_sapien():  # a torch-only GPU machine: the torch simulator's GPU tests
        cmd.append("tests/sim")
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    return [line.strip() for line in res.stdout.splitlines() if "::" in line and not line.startswith(" ")]


def run_tests(cpu: bool, timeout: float, rec: Recorder) -> dict:
    """Each GPU test in its own pytest process, with its own timeout (explicit ids; a failure stops nothing)."""
    ids = _collect_gpu_tests()
    counts = {"passed": 0, "failed": 0, "skipped": 0, "timeout": 0, "collected": len(ids)}
    for tid in ids:
        if cpu:  # the GPU tests skip without a GPU: collecting them is the check
            rec.row("tests", tid, {"status": "collected"})
            continue
        t0 = time.perf_counter()
        try:
            res = subprocess.run([sys.executable, "-m", "pytest", tid, "-q", "--tb=short", "-p", "no:cacheprovider"],
                                 cwd=ROOT, capture_output=True, text=True, timeout=timeout)
            out = (res.stdout + res.stderr).strip().splitlines()
            status = "passed" if res.returncode == 0 and any(" passed" in x for x in out[-3:]) else (
                "skipped" if res.returncode == 0 else "failed")
            row = {"status": status, "tail": out[-15:] if status == "failed" else out[-1:]}
        except subprocess.TimeoutExpired:
            status, row = "timeout", {"status": "timeout", "error": f"timed out after {timeout:g} s"}
        if status in ("failed", "timeout"):
            row.setdefault("error", status)
        counts[status] += 1
        row["seconds"] = time.perf_counter() - t0
        rec.row("tests", tid, row)
        print(f"test  {status:8s} {tid}", flush=True)
    return {**counts, "ok": counts["failed"] == 0 and counts["timeout"] == 0}


def _timed(run_once, repeats: int) -> tuple[float, list[float]]:
    """(median of the timed seconds, all of them) over ``repeats`` >= 3 calls, the first one discarded."""
    import statistics

    times = []
    for _ in range(max(3, repeats)):
        t0 = time.perf_counter()
        run_once()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:]), times


def sim_speed(task: str, num_envs: int, steps: int, backend: str, repeats: int = 3) -> dict:
    """Env steps/s of ``task`` (state obs, random actions) over ``steps`` steps, median of ``repeats`` timed runs
    (the first discarded)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (PickCube-v1, TwoRobotPickCube-v1)
    import torch

    import cvm_bench.tasks  # noqa: F401

    render = {"render_backend": "cpu"} if backend == "cpu" else {}
    env = gym.make(task, num_envs=num_envs, obs_mode="state", sim_backend=backend, **render)
    try:
        env.action_space.seed(0)
        env.reset(seed=0)
        actions = [env.action_space.sample() for _ in range(steps)]

        def once():
            for a in actions:  # GPU sim: no env is reset (a finished one steps on at the same cost); the CPU
                # sim's single env is reset where its episode ends
                _, _, term, trunc, _ = env.step(a)
                if backend == "cpu" and bool((term | trunc).any()):
                    env.reset()
            if torch.cuda.is_available():
                torch.cuda.synchronize()

        dt, times = _timed(once, repeats)
    finally:
        env.close()
    return {"task": task, "num_envs": num_envs, "steps": steps, "env_steps_per_s": num_envs * steps / dt,
            "seconds": times}


def maniskill_gpu_ready(cpu: bool) -> str | None:
    """None when ManiSkill's sim can run here (``--cpu``: the CPU sim); else why not (the part is skipped)."""
    if not _has_sapien():
        return "SAPIEN / ManiSkill are not installed (a torch-only machine: run --parts tests,torchsim)"
    if cpu:
        return None
    sys.path.insert(0, str(ROOT))
    from cvm_bench.commands.doctor import physx_gpu_library

    lib = physx_gpu_library()
    if not lib["present"]:
        return f"SAPIEN's PhysX GPU library is missing ({lib['path']}): `cvm-bench doctor` says how to stage it"
    return None


def sim_part(cpu: bool, rec: Recorder, repeats: int) -> list[dict]:
    backend = "cpu" if cpu else "physx_cuda"
    big, huge, steps = (1, 1, 3) if cpu else (1024, 4096, 100)
    groups = [("TwoRobotPickCube-v1", ["CVM-Grasp-v1", "CVM-Handover-v1"], [big]),
              ("PickCube-v1", ["CVM-RoomCoverage-Easy-v1"], sorted({big, huge}))]
    rows = []
    for ref, tasks, sizes in groups:
        for n in sizes:
            ref_sps = None
            for t in [ref, *tasks]:
                try:
                    r = sim_speed(t, n, steps, backend, repeats)
                    if t == ref:
                        ref_sps = r["env_steps_per_s"]
                    r = dict(r, reference=ref, vs_reference=r["env_steps_per_s"] / ref_sps if ref_sps else None)
                except Exception as e:  # noqa: BLE001  (recorded; the next row still runs)
                    r = {"task": t, "num_envs": n, "error": f"{type(e).__name__}: {e}"}
                rows.append(r)
                rec.row("sim", f"{t} N={n}", r)
                vs = f"x{r['vs_reference']:.2f} {ref}" if r.get("vs_reference") else ""
                print(f"sim  {t:28s} N={n:5d}  " + (f"{r['env_steps_per_s']:11.0f} env-steps/s  {vs}"
                      if "error" not in r else f"FAILED: {r['error']}"), flush=True)
    return rows


def coverage_part(cpu: bool, rec: Recorder, repeats: int) -> list[dict]:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from coverage_speed import coverage_alone  # benchmarks/coverage_speed.py's measurement (>= 3 calls timed)

    only = {("torch+C", "cpu")} | (set() if cpu else {("torch", "cuda")})
    rows = []
    for n in ([4] if cpu else [512, 4096]):
        try:
            got = coverage_alone([n], max(3, 2 if cpu else 10), "1F6R-easy", 0, only=only)
        except Exception as e:  # noqa: BLE001
            got = [{"num_envs": n, "error": f"{type(e).__name__}: {e}"}]
        for r in got:
            rows.append(r)
            rec.row("coverage", f"{r.get('impl', '?')} {r.get('device', '')} N={n}", r)
    return rows


def train_part(cpu: bool, rec: Recorder, repeats: int) -> dict:
    from cvm_bench.suites.throughput import measure

    n, steps = (1, 64) if cpu else (512, 512 * 64)
    try:
        res = measure("CVM-RoomCoverage-Easy-v1", ["ppo", "cvm"], steps, num_envs=n, progress=False, repeats=repeats,
                      overrides={"sim_backend": "cpu"} if cpu else None)
    except Exception as e:  # noqa: BLE001
        res = {"error": f"{type(e).__name__}: {e}"}
    rec.row("train", f"ppo, cvm N={n}", res)
    for m, r in res.get("methods", {}).items():
        print(f"train  {m:4s} N={n}  {r['steps_per_s']:10.0f} env-steps/s  overhead vs ppo {r['overhead_pct']:.1f}%",
              flush=True)
    return res


def _bonus_row(device: str, n: int, repeats: int) -> dict:
    """CVM's covariance bonus alone: a T=64 scan over N envs, d=32 (the per-iteration bonus of a rollout)."""
    import torch

    from cvm_bench.agents.intrinsic.covariance import CVMBonus

    gen = torch.Generator(device=device).manual_seed(0)
    u = torch.randn(64, n, 32, device=device, generator=gen)
    cov = CVMBonus(32, num_envs=n, device=device)

    def once():
        cov.scan(u)
        if device == "cuda":
            torch.cuda.synchronize()

    dt, times = _timed(once, repeats)
    return {"num_envs": n, "env_steps_per_s": 64 * n / dt, "seconds": times}


def torchsim_part(cpu: bool, rec: Recorder, repeats: int) -> dict:
    """torch alone (no SAPIEN): the CVM bonus, the torch simulator's env steps (coverage included) on CUDA (the CPU
    with --cpu, tiny sizes), then PPO / PPO+CVM training on it. Under 5 minutes on one GPU."""
    import gymnasium as gym
    import torch

    import cvm_bench  # noqa: F401  (registers the ids; the torch path imports no SAPIEN)
    from cvm_bench.suites.throughput import measure

    device = "cpu" if cpu else "cuda"
    task = "CVM-RoomCoverage-Easy-v1"
    out: dict = {"bonus": [], "env": []}
    for n in ([8] if cpu else [4096]):
        try:
            r = _bonus_row(device, n, repeats)
        except Exception as e:  # noqa: BLE001
            r = {"num_envs": n, "error": f"{type(e).__name__}: {e}"}
        out["bonus"].append(r)
        rec.row("torchsim", f"cvm bonus N={n}", r)
    sizes = [("egocentric", 8), ("egocentric", 16), ("depth", 8)] if cpu else [
        ("egocentric", 4096), ("egocentric", 65536), ("depth", 4096)]
    steps = 3 if cpu else 50
    for mode, n in sizes:
        try:
            env = gym.make(task, num_envs=n, sim_backend="torch", device=device, obs_mode=mode, image_size=64,
                           layout_seed=0, max_episode_steps=500)
            env.reset(seed=0)
            acts = torch.randint(0, 7, (steps, n), device=device)

            def once(env=env, acts=acts):
                for a in acts:
                    env.step(a)
                if device == "cuda":
                    torch.cuda.synchronize()

            dt, times = _timed(once, repeats)
            mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else 0.0
            r = {"obs_mode": mode, "num_envs": n, "env_steps_per_s": n * steps / dt, "max_gpu_mem_gib": mem,
                 "seconds": times}
            print(f"torchsim  {mode:10s} N={n:6d}  {r['env_steps_per_s']:12.0f} env-steps/s  peak {mem:.1f} GiB",
                  flush=True)
            del env
        except Exception as e:  # noqa: BLE001  (recorded; the next size still runs)
            r = {"obs_mode": mode, "num_envs": n, "error": f"{type(e).__name__}: {e}"}
            print(f"torchsim  {mode} N={n} FAILED: {type(e).__name__}: {e}", flush=True)
        out["env"].append(r)
        rec.row("torchsim", f"env {mode} N={n}", r)
    n, train_steps = (8, 8 * 64) if cpu else (4096, 4096 * 64 * 3)
    try:
        train = measure(task, ["ppo", "cvm"], train_steps, num_envs=n, progress=False,
                        overrides={"sim_backend": "torch", "device": device, "obs_mode": "egocentric",
                                   "env_kwargs": {"layout_seed": 0, "max_episode_steps": 500}})
    except Exception as e:  # noqa: BLE001
        train = {"error": f"{type(e).__name__}: {e}"}
    rec.row("torchsim", f"train ppo, cvm N={n}", train)
    for m, r in train.get("methods", {}).items():
        print(f"torchsim train {m:4s} N={n}  {r['steps_per_s']:10.0f} env-steps/s  overhead vs ppo "
              f"{r['overhead_pct']:.1f}%", flush=True)
    out["train"] = train
    return out


class Recorder:
    """Rows as they complete: ``gpu_check.json`` (the summary, every row) and ``gpu_check.junit.xml`` (one test
    case per row), both rewritten after every row."""

    def __init__(self, out: Path, summary: dict):
        self.out, self.summary, self.rows = out, summary, []

    def row(self, part: str, name: str, result) -> None:
        err = result.get("error") if isinstance(result, dict) else None
        status = result.get("status") if isinstance(result, dict) else None
        self.rows.append({"part": part, "name": name, "ok": err is None, "skipped": status == "skipped",
                          "error": err, "result": result})
        self.flush()

    def flush(self) -> None:
        from xml.sax.saxutils import escape, quoteattr

        self.summary["rows"] = self.rows
        (self.out / "gpu_check.json").write_text(json.dumps(self.summary, indent=1, default=str))
        cases = []
        for r in self.rows:
            secs = r["result"].get("seconds", 0.0) if isinstance(r["result"], dict) else 0.0
            secs = secs if isinstance(secs, (int, float)) else sum(secs)
            body = (f"<failure message={quoteattr(str(r['error']))}>{escape(json.dumps(r['result'], default=str)[:4000])}"
                    f"</failure>" if not r["ok"] else "<skipped/>" if r["skipped"] else "")
            cases.append(f"  <testcase classname={quoteattr('gpu_check.' + r['part'])} name={quoteattr(r['name'])} "
                         f"time=\"{secs:.3f}\">{body}</testcase>")
        fails = sum(not r["ok"] for r in self.rows)
        (self.out / "gpu_check.junit.xml").write_text(
            f'<?xml version="1.0" encoding="utf-8"?>\n<testsuite name="gpu_check" tests="{len(self.rows)}" '
            f'failures="{fails}">\n' + "\n".join(cases) + "\n</testsuite>\n")


def _failed(result) -> bool:
    """A part's result holds an error (a part's own, or one row's of the sim / torchsim parts)."""
    if isinstance(result, list):
        rows = result
    elif isinstance(result, dict):
        rows = [result, *result.get("env", []), *result.get("bonus", [])]
        if isinstance(result.get("train"), dict):
            rows.append(result["train"])
    else:
        rows = [result]
    return any(isinstance(r, dict) and "error" in r for r in rows)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="tests,sim,coverage,train,torchsim",
                   help="comma-separated: tests, sim, coverage, train, torchsim")
    p.add_argument("--out", default=os.environ.get("OUT", "."), help="folder of gpu_check.json")
    p.add_argument("--cpu", action="store_true", help="CPU sim, tiny sizes: a check of this script")
    p.add_argument("--test-timeout", type=float, default=120.0, help="seconds for each GPU test")
    p.add_argument("--repeats", type=int, default=3, help="timed iterations per speed (>= 3; the first discarded)")
    args = p.parse_args()
    parts = [s.strip() for s in args.parts.split(",") if s.strip()]
    valid = ("tests", "sim", "coverage", "train", "torchsim")
    bad = [s for s in parts if s not in valid]
    if bad or not parts:
        p.error(f"unknown part(s) {bad or parts}; valid parts: {', '.join(valid)}")
    if args.repeats < 3:
        p.error(f"--repeats must be >= 3 (the first timed iteration is discarded), got {args.repeats}")
    import torch

    if not args.cpu and not torch.cuda.is_available():
        p.error("no CUDA device is visible to torch; run on a GPU machine, or pass --cpu to check the script")
    summary: dict = {"cpu": args.cpu, "device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = Recorder(out, summary)
    funcs = {"tests": lambda: run_tests(args.cpu, args.test_timeout, rec),
             "sim": lambda: sim_part(args.cpu, rec, args.repeats),
             "coverage": lambda: coverage_part(args.cpu, rec, args.repeats),
             "train": lambda: train_part(args.cpu, rec, args.repeats),
             "torchsim": lambda: torchsim_part(args.cpu, rec, args.repeats)}
    for part in parts:
        t0 = time.perf_counter()
        why_not = maniskill_gpu_ready(args.cpu) if part in ("sim", "train") else None
        if why_not is not None:
            summary[part] = {"skipped": why_not}
            rec.row(part, part, {"status": "skipped", "reason": why_not})
            print(f"{part} skipped: {why_not}", flush=True)
            continue
        try:
            summary[part] = funcs[part]()
        except Exception as e:  # noqa: BLE001  (recorded; the next part still runs)
            summary[part] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]}
            rec.row(part, part, summary[part])
            print(f"{part} FAILED: {type(e).__name__}: {e}", flush=True)
        summary[f"{part}_seconds"] = time.perf_counter() - t0
        rec.flush()
    if "tests" in summary and isinstance(summary["tests"], dict):
        t = summary["tests"]
        print("tests  " + ("passed" if t.get("ok") else "FAILED") + f"  {json.dumps({k: t.get(k) for k in ('collected', 'passed', 'failed', 'skipped', 'timeout')})}")
    failed = [k for k in parts if _failed(summary[k])]
    ok = not failed and summary.get("tests", {"ok": True}).get("ok", False)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
