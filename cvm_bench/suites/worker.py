"""One suite run in its own process: :func:`execute_run` starts it, :func:`worker_main` is it.

``execute_run`` (the parent's half; the runner calls it from a thread, Ray as a remote task) starts
``python -m cvm_bench.suites.worker RUN_DIR``, hands it the run's ``bench.json`` record on stdin,
waits, and reads the outcome from the exit code:

    0                  trained to final.json                               -> "done"
    ALREADY_DONE_EXIT  final.json appeared before it got the lock           -> "already-done"
    BUSY_EXIT          another process holds the run's lock (suites/lock)   -> "busy"
    MISMATCH_EXIT      the folder holds a run of another config             -> "failed"
    DIVERGED_EXIT      training diverged (cvm_bench.errors; the log names what) -> "failed"
    anything else      a crash (the log, ``RUN_DIR/runner.log``, tells)     -> "failed"

``worker_main`` (the child) dies with its parent (``PR_SET_PDEATHSIG``), takes the run's lock for
its whole life, records ``bench.json``, and trains with ``resume=True``: a run with checkpoints
continues from its newest one. It appends each training call's wall and CPU seconds to
``usage.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from cvm_bench.io import atomic_write_json
from cvm_bench.suites.lock import BUSY_EXIT, acquire_run_lock, busy_message
from cvm_bench.suites.suite import same_run_request

MISMATCH_EXIT = 3       # the run folder holds a run of a different config
ALREADY_DONE_EXIT = 76  # final.json appeared before this process got the lock (another runner finished it)
LOG_NAME = "runner.log"
USAGE_NAME = "usage.json"  # wall and CPU seconds of every train() call of the run
WORKER_MODULE = "cvm_bench.suites.worker"  # the child: python -m WORKER_MODULE RUN_DIR


def run_state(run_dir: Path) -> str:
    """``done`` (final.json), ``resumable`` (a checkpoint, no final.json) or ``pending`` (nothing trained)."""
    if (run_dir / "final.json").exists():
        return "done"
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("ckpt_*.pt")):
        return "resumable"
    return "pending"


# ---------------------------------------------------------------------------- the parent's half
def _worker_env(threads: int, gpu: int | None = None) -> dict[str, str]:
    env = dict(os.environ)
    if gpu is not None:  # one GPU per run when the machine has several
        env["CUDA_VISIBLE_DEVICES"] = str(gpu)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[k] = str(threads)
    env.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
    return env


_CHILDREN: set[subprocess.Popen] = set()
_CHILDREN_LOCK = threading.Lock()


def execute_run(bench: dict[str, Any], run_dir: str, threads: int = 1, gpu: int | None = None) -> dict[str, Any]:
    """Train one run in a child process (blocking); returns {"run_id", "status", "returncode", "seconds", "log",
    "log_tail"}.

    status: "done", "already-done", "busy" or "failed" (see the module docstring). Safe to call from
    threads and as a Ray task. ``bench`` is the run's ``bench.json`` content; ``gpu`` (an index)
    restricts the child to that GPU via CUDA_VISIBLE_DEVICES.
    """
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    log = d / LOG_NAME
    with open(log, "a") as logf:
        logf.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} runner pid {os.getpid()} starts {bench['run_id']}\n")
        logf.flush()
        # the request travels on the child's stdin, never as a file: a runner killed at any moment
        # leaves nothing stale behind
        proc = subprocess.Popen(
            [sys.executable, "-m", WORKER_MODULE, str(d), "--threads", str(threads)],
            stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.PIPE, env=_worker_env(threads, gpu))
        with _CHILDREN_LOCK:
            _CHILDREN.add(proc)
        try:
            try:
                try:
                    proc.stdin.write(json.dumps(bench).encode())
                    proc.stdin.close()
                except BrokenPipeError:  # the child died before reading it: its exit code tells
                    pass
                rc = proc.wait()
            except BaseException:  # interrupted (Ctrl-C in an in-process caller): stop the child too
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                raise
        finally:
            with _CHILDREN_LOCK:
                _CHILDREN.discard(proc)
    if rc == BUSY_EXIT:
        status = "busy"
    elif rc in (0, ALREADY_DONE_EXIT) and (d / "final.json").exists():
        status = "done" if rc == 0 else "already-done"
    else:
        status = "failed"
    tail = ""
    if status == "failed":
        try:
            tail = "\n".join(log.read_text(errors="replace").splitlines()[-5:])
        except OSError:
            pass
    return {"run_id": bench["run_id"], "status": status, "returncode": rc, "seconds": time.perf_counter() - t0,
            "log": str(log), "log_tail": tail}


def terminate_children() -> None:
    """Stop every child this process's ``execute_run`` calls have running (SIGTERM, then SIGKILL after 10 s)."""
    with _CHILDREN_LOCK:
        procs = list(_CHILDREN)
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()


# ---------------------------------------------------------------------------- the child's half
def worker_main(run_dir: str, request: str | None, threads: int) -> int:
    """Child process: lock the run folder, record bench.json (the request: a file or stdin), train
    (resuming), exit 0 when final.json exists; else one of the exit codes above."""
    from cvm_bench.process import die_with_parent

    die_with_parent()
    d = Path(run_dir)
    lock = acquire_run_lock(d)  # held for the life of the process
    if lock is None:
        print(busy_message(d), flush=True)
        return BUSY_EXIT
    bench = json.loads(Path(request).read_text() if request else sys.stdin.read())
    old_path = d / "bench.json"
    if old_path.exists() and run_state(d) == "pending":
        # no checkpoint and no final.json: a start that failed before training anything; the
        # (corrected) config now asked for replaces its record instead of being refused
        old_path.unlink()
    if old_path.exists():
        try:
            old = json.loads(old_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            print(f"{old_path}: unreadable ({e}); not touching the run", flush=True)
            return MISMATCH_EXIT
        if not same_run_request(old, bench):  # the same hash, or an older record of the same config
            print(f"{d}: holds a run of a different config (bench.json hash {old.get('config_hash')} != "
                  f"{bench['config_hash']}); not touching it", flush=True)
            return MISMATCH_EXIT
    else:
        atomic_write_json(old_path, bench)
    if (d / "final.json").exists():
        print(f"{d}: already finished (final.json exists)", flush=True)
        return ALREADY_DONE_EXIT
    import torch

    torch.set_num_threads(threads)
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.training import checkpoint_paths, train

    cfg = TrainConfig.from_dict(bench["config"])
    ckpts = checkpoint_paths(d)
    print(f"resuming from {ckpts[-1].relative_to(d)}" if ckpts else "starting", flush=True)
    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    from cvm_bench.errors import DIVERGED_EXIT, DivergenceError

    try:
        final = train(cfg, d, resume=True, progress=False)
    except DivergenceError as e:  # one line in the log; its checkpoints stay as they were
        print(f"{bench['run_id']}: {e}", flush=True)
        return DIVERGED_EXIT
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - cpu0
    # CPU seconds of each train() call (this process + its reaped env workers): unlike wall time,
    # they hardly move when other jobs share the machine. Read by `cvm-bench throughput` and the
    # leaderboard's throughput table.
    start_steps = int(ckpts[-1].stem.split("_")[1]) * cfg.batch_size if ckpts else 0
    _record_usage(d, {"wall_s": wall, "cpu_s": cpu, "env_steps_from": start_steps,
                      "env_steps_to": final.get("env_steps"), "threads": threads})
    print(f"finished {bench['run_id']} in {wall:.1f}s ({cpu:.1f} CPU s): {json.dumps(final)}", flush=True)
    return 0


def _record_usage(run_dir: Path, segment: dict[str, Any]) -> None:
    """Append one train() call to ``usage.json``: {"segments": [...], "wall_s", "cpu_s", "env_steps"} (totals)."""
    path = run_dir / USAGE_NAME
    try:
        segments = json.loads(path.read_text())["segments"] if path.exists() else []
    except (OSError, ValueError, KeyError, TypeError):
        segments = []
    segments.append(segment)
    atomic_write_json(path, {
        "segments": segments, "wall_s": sum(x["wall_s"] for x in segments),
        "cpu_s": sum(x["cpu_s"] for x in segments),
        "env_steps": sum((x["env_steps_to"] or 0) - x["env_steps_from"] for x in segments)})


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process and of its terminated, waited-for children."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main(argv: list[str] | None = None) -> int:
    """``python -m cvm_bench.suites.worker RUN_DIR [--request FILE] [--threads N]`` (started by the runner)."""
    p = argparse.ArgumentParser(prog=f"python -m {WORKER_MODULE}",
                                description="internal: train one suite run (started by `cvm-bench run`)")
    p.add_argument("run_dir", help="the run folder")
    p.add_argument("--request", default=None, help="a file with the run's bench.json content (default: stdin)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    return worker_main(a.run_dir, a.request, a.threads)


if __name__ == "__main__":
    sys.exit(main())
