"""Training throughput of several methods side by side (the paper's Table 4): env steps/s and overhead vs PPO.

Every method trains the same task for the same number of env steps with the
same envs and seeds, each in its own child process (``runner.execute_run``),
one at a time so they never compete for the CPU. With ``repeats > 1`` the
methods run round-robin (ppo, cvm, rnd, ppo, cvm, rnd, ...) and the median
steps/s of each method is kept, which evens out slow drifts of the machine's
load. Steps/s is the trainer's own ``final.json["sps"]``: env steps divided by
training time (evaluation excluded). Overhead = (sps_ppo - sps) / sps_ppo. On a
shared machine wall-clock steps/s swings with the other jobs' load, so each run's
CPU seconds (``usage.json``) are reported too: env steps per CPU second of the
run's process tree, and the overhead computed from those.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from cvm_bench.suites.results import load_run
from cvm_bench.suites.runner import USAGE_NAME, execute_run
from cvm_bench.suites.suite import run_config_hash

BASELINE = "ppo"


def measure(task: str, methods: list[str], steps: int, seeds: list[int] = (0,), num_envs: int | None = None,
            repeats: int = 1, threads: int = 1, overrides: dict[str, Any] | None = None,
            runs_dir: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """Train each method ``repeats`` x len(seeds) times; returns the ``--json`` result dict.

    Result: {"task", "steps", "num_envs", "seeds", "repeats", "methods": {name: {"steps_per_s",
    "overhead_pct", "steps_per_cpu_s", "overhead_cpu_pct", "runs": [steps/s of each run],
    "runs_per_cpu_s": [...]}}}; the ``*_cpu_*`` figures divide by the CPU seconds of training
    (the run's process tree), which other jobs on a shared machine barely change. ``ppo`` (plain PPO) is added first
    when missing. Raises ValueError for an unknown method or a failed run (naming its log).
    """
    if num_envs is not None and (isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1):
        raise ValueError(f"num_envs must be an integer >= 1 (or None for the trainer's default), got {num_envs!r}")
    if steps < 1 or repeats < 1 or not seeds:
        raise ValueError(f"need steps >= 1, repeats >= 1 and at least one seed (got {steps}, {repeats}, {seeds})")
    methods = [m for m in dict.fromkeys(methods) if m]
    if not methods:
        raise ValueError("--methods is empty")
    if BASELINE not in methods:
        methods = [BASELINE, *methods]
    from cvm_bench.training import check_method

    for m in methods:
        check_method(m)
    from cvm_bench.agents.config import TrainConfig, check_kwargs

    def config(m: str, seed: int) -> dict[str, Any]:
        return {"task": task, "method": m, "seed": seed, "total_steps": steps, "eval_episodes": 0,
                **({"num_envs": num_envs} if num_envs is not None else {}), **(overrides or {})}

    for m in methods:  # a bad override, task or keyword is refused here, before any run starts
        cfg = TrainConfig.from_dict(config(m, seeds[0]))
        check_kwargs(cfg)  # the torch simulator's task class refuses a task it does not run
        if cfg.sim_backend != "torch":
            from cvm_bench.agents.envs import check_task

            check_task(task)
    base = BASELINE
    tmp = None
    if runs_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="cvm-bench-throughput-")
        runs_dir = tmp.name
    runs_dir = Path(runs_dir)
    per_method: dict[str, list[float]] = {m: [] for m in methods}
    per_cpu: dict[str, list[float]] = {m: [] for m in methods}
    order = [(r, seed, m) for r in range(repeats) for seed in seeds for m in methods]
    try:
        for i, (r, seed, m) in enumerate(order):
            cfg = config(m, seed)
            run_id = f"{task}__{m}__s{seed}__r{r}"
            bench = {"suite": "throughput", "entry": m, "label": m, "run_id": run_id, "config": cfg,
                     "config_hash": run_config_hash(cfg)}
            if progress:
                print(f"[{i + 1}/{len(order)}] {m} seed {seed} (repeat {r + 1}) ...", file=sys.stderr, flush=True)
            res = execute_run(bench, str(runs_dir / run_id), threads)
            if res["status"] != "done":
                raise ValueError(f"throughput run {run_id} {res['status']} (exit code {res['returncode']}); "
                                 f"log {res['log']}:\n{res['log_tail']}")
            final = load_run(runs_dir / run_id).final
            usage = json.loads((runs_dir / run_id / USAGE_NAME).read_text())
            sps, cpu_sps = float(final["sps"]), usage["env_steps"] / max(usage["cpu_s"], 1e-9)
            per_method[m].append(sps)
            per_cpu[m].append(cpu_sps)
            if progress:
                print(f"    {sps:,.1f} env steps/s ({cpu_sps:,.1f} per CPU second)", file=sys.stderr, flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    med = {m: statistics.median(v) for m, v in per_method.items()}
    med_cpu = {m: statistics.median(v) for m, v in per_cpu.items()}
    out = {"task": task, "steps": steps, "num_envs": num_envs, "seeds": list(seeds), "repeats": repeats,
           "methods": {}}
    for m in methods:
        out["methods"][m] = {
            "steps_per_s": med[m], "overhead_pct": 100.0 * (med[base] - med[m]) / med[base],
            "steps_per_cpu_s": med_cpu[m],
            "overhead_cpu_pct": 100.0 * (med_cpu[base] - med_cpu[m]) / med_cpu[base],
            "runs": per_method[m], "runs_per_cpu_s": per_cpu[m],
        }
    out["methods"][base]["overhead_pct"] = out["methods"][base]["overhead_cpu_pct"] = 0.0
    return out

