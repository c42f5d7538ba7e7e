"""Run a suite: every (task, method, seed) as its own training process; locally or on Ray; resumable.

Each run is a child process ``python -m cvm_bench.suites.runner --worker RUN_DIR``
that trains ``bench.json``'s config with ``cvm_bench.agents.rundir.train(...,
resume=True)``. That gives

- isolation: a crashing run (or a simulator segfault) fails only itself;
- resume: a finished run (``final.json``) is skipped, an interrupted one
  continues from its newest checkpoint (the trainer's resume is exact on CPU);
- kill-safety: every file of a run is written atomically by the trainer, and a
  child dies with its parent (``PR_SET_PDEATHSIG``), so killing the runner at
  any moment loses no finished result and leaves no orphan training;
- no collisions: the child holds an exclusive ``flock`` on ``RUN_DIR/.lock``
  while it trains, so a second runner on the same folder skips that run
  (reported as ``busy``) instead of writing into it.

Locally a thread pool keeps ``max_parallel`` children running; with ``--ray``
the same ``execute_run`` function is a ``ray.remote`` task (Ray schedules it
on any node; the output folder must then be on storage every node sees).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from cvm_bench.suites.results import atomic_write_json
from cvm_bench.suites.suite import RunSpec, Suite, config_hash

BUSY_EXIT = 75        # EX_TEMPFAIL: another process holds the run's lock
MISMATCH_EXIT = 3     # the run folder holds a run of a different config
ALREADY_DONE_EXIT = 76  # final.json appeared before this process got the lock (another runner finished it)
LOCK_NAME = ".lock"
LOG_NAME = "runner.log"
USAGE_NAME = "usage.json"  # wall and CPU seconds of the last train() call of the run


# ---------------------------------------------------------------------------- parent side
def _run_state(run_dir: Path) -> str:
    if (run_dir / "final.json").exists():
        return "done"
    if (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("ckpt_*.pt")):
        return "resumable"
    return "pending"


def _bench_record(suite: Suite, spec: RunSpec) -> dict[str, Any]:
    return {"suite": suite.name, "entry": spec.entry, "label": spec.label, "run_id": spec.run_id,
            "task": spec.task, "seed": spec.seed, "config": spec.config, "config_hash": spec.config_hash}


def check_existing(suite: Suite, out: Path) -> None:
    """Raise ValueError when a run folder under ``out`` was made by a different config of the same run id."""
    problems = []
    for spec in suite.runs():
        p = out / spec.run_id / "bench.json"
        if not p.exists() or _run_state(p.parent) == "pending":
            continue  # nothing trained yet (e.g. a start that failed): the corrected config may take it
        try:
            old = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            problems.append(f"{p}: unreadable ({e})")
            continue
        if old.get("config_hash") != spec.config_hash:
            oc, nc = old.get("config", {}), spec.config
            diff = sorted(k for k in set(oc) | set(nc) if oc.get(k) != nc.get(k))
            problems.append(f"{p.parent}: made with a different config ({', '.join(diff) or 'hash'} differ: "
                            + ", ".join(f"{k} {oc.get(k)!r} -> {nc.get(k)!r}" for k in diff[:3]) + ")")
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise ValueError("the output folder holds runs of a different suite configuration; use another --out "
                         "or remove them: " + "; ".join(problems[:3]) + more)


def _tail_env_steps(run_dir: Path) -> int:
    """env_steps of the last complete line of ``metrics.jsonl`` (0 when none)."""
    p = run_dir / "metrics.jsonl"
    try:
        with open(p, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return 0
    for line in reversed(lines):
        try:
            return int(json.loads(line).get("env_steps", 0))
        except (ValueError, AttributeError):
            continue
    return 0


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
    """Train one run in a child process (blocking); returns {"run_id", "status", "returncode", "seconds", "log"}.

    status: "done" (trained to final.json), "already-done" (another runner finished
    it first), "busy" (another process holds the run's lock), "failed" (see the
    log: ``RUN_DIR/runner.log``). Safe to call from
    threads and as a Ray task. ``bench`` is the run's ``bench.json`` content; ``gpu``
    (an index) restricts the child to that GPU via CUDA_VISIBLE_DEVICES.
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
            [sys.executable, "-m", "cvm_bench.suites.runner", "--worker", str(d), "--threads", str(threads)],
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


def _terminate_children() -> None:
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


def cuda_device_count() -> int:
    """NVIDIA GPUs torch sees here (0 without torch/CUDA)."""
    try:
        import torch

        return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:  # noqa: BLE001
        return 0


def check_cpu_sized(suite: Suite, gpus: int) -> None:
    """Raise ValueError when a GPU-sized suite (hundreds of envs per run) would run on the CPU sim here."""
    if gpus > 0:
        return
    limit = 8 * (os.cpu_count() or 1)
    # the torch simulator batches its envs in one process: any N fits a CPU
    big = max((s.config.get("num_envs", 1) for s in suite.runs() if s.config.get("sim_backend") != "torch"), default=1)
    if big > limit:
        raise ValueError(
            f"suite {suite.name!r} runs {big} envs per run, sized for GPU simulation, but this machine has no "
            f"CUDA GPU: on the CPU sim each env is a process ({os.cpu_count()} cores here). Run it on a GPU "
            f"machine or Ray cluster (--ray), lower num_envs in a copy of the suite, or pass --force")


def default_parallel(threads: int, gpus: int = 0) -> int:
    """Runs at once on this machine: one per GPU when there are GPUs (each run simulates on its
    GPU), else one per ``threads`` CPU cores."""
    if gpus > 0:
        return gpus
    return max(1, (os.cpu_count() or 1) // max(1, threads))


class _Progress:
    """A bar over the whole suite in env steps (finished budgets + running runs' progress)."""

    def __init__(self, specs: list[RunSpec], out: Path, done: set[str], enabled: bool):
        self.specs = {s.run_id: s for s in specs}
        self.out, self.done, self.running, self.failed, self.busy = out, set(done), set(), set(), set()
        self.total = sum(s.config["total_steps"] for s in specs)
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit="step", unit_scale=True, desc="suite", file=sys.stderr,
                            dynamic_ncols=True, smoothing=0.05, mininterval=1.0, disable=None)
        self.refresh()

    def refresh(self) -> None:
        if self.bar is None:
            return
        steps = sum(self.specs[r].config["total_steps"] for r in self.done)
        steps += sum(min(_tail_env_steps(self.out / r), self.specs[r].config["total_steps"]) for r in self.running)
        self.bar.n = steps
        post = {"done": f"{len(self.done)}/{len(self.specs)}", "running": len(self.running)}
        if self.failed:
            post["failed"] = len(self.failed)
        if self.busy:
            post["busy"] = len(self.busy)
        self.bar.set_postfix(post, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.refresh()
            self.bar.close()


def run_suite(suite: Suite, out: str | Path, ray_address: str | None = None, max_parallel: int | None = None,
              threads: int = 1, dry_run: bool = False, progress: bool = True,
              check_registries: bool = True, gpus_per_run: float | None = None,
              force: bool = False) -> dict[str, Any]:
    """Run every run of ``suite`` not finished yet under ``out``; returns a summary dict.

    Summary: {"suite", "out", "runs", "skipped" (finished before), "done", "failed" [run ids],
    "busy" [run ids held by another runner], "seconds"}. Raises ValueError for a bad
    suite (unregistered task/method) or an output folder made by another config.
    """
    out = Path(out).resolve()
    if max_parallel is not None and max_parallel < 1:
        raise ValueError(f"--max-parallel must be >= 1, got {max_parallel}")
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    if check_registries:  # every run's config, before anything is written
        suite.validate()
    check_existing(suite, out)
    if not ray_address and not force and not dry_run:  # a dry run validates and lists; it runs nothing
        check_cpu_sized(suite, cuda_device_count())
    specs = suite.runs()
    states = {s.run_id: _run_state(out / s.run_id) for s in specs}
    finished = {r for r, st in states.items() if st == "done"}
    todo = [s for s in specs if s.run_id not in finished]
    summary: dict[str, Any] = {"suite": suite.name, "out": str(out), "runs": len(specs), "skipped": len(finished),
                               "done": 0, "failed": [], "busy": [], "seconds": 0.0}
    if dry_run:
        for s in specs:
            print(f"{states[s.run_id]:>9}  {s.run_id}", file=sys.stderr)
        summary["pending"] = [s.run_id for s in todo]
        return summary
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "suite.json", {"name": suite.name, "description": suite.description,
                                           "path": suite.path, "runs": [s.run_id for s in specs],
                                           "suite_hash": config_hash({s.run_id: s.config for s in specs})})
    t0 = time.perf_counter()
    bar = _Progress(specs, out, finished, progress)
    results: list[dict[str, Any]] = []
    try:
        if ray_address:
            results = _run_ray(suite, todo, out, ray_address, max_parallel, threads, bar, gpus_per_run)
        else:
            gpus = cuda_device_count()
            results = _run_local(suite, todo, out, max_parallel or default_parallel(threads, gpus), threads, bar,
                                 gpus)
    finally:
        bar.close()
    for r in results:
        if r["status"] == "done":
            summary["done"] += 1
        elif r["status"] == "already-done":
            summary["skipped"] += 1
        elif r["status"] == "busy":
            summary["busy"].append(r["run_id"])
        else:
            summary["failed"].append(r["run_id"])
            print(f"run {r['run_id']} failed (exit code {r['returncode']}); log: {r['log']}\n{r['log_tail']}",
                  file=sys.stderr)
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    return summary


def _record(bar: _Progress, res: dict[str, Any]) -> None:
    rid = res["run_id"]
    bar.running.discard(rid)
    {"done": bar.done, "already-done": bar.done, "busy": bar.busy}.get(res["status"], bar.failed).add(rid)
    bar.refresh()
    if bar.bar is None or bar.bar.disable:  # no bar (not a terminal, e.g. CI logs): one line per run
        print(f"[{len(bar.done)}/{len(bar.specs)}] {res['status']:>12}  {rid}", file=sys.stderr, flush=True)


def _run_local(suite: Suite, todo: list[RunSpec], out: Path, max_parallel: int, threads: int,
               bar: _Progress, gpus: int = 0) -> list[dict[str, Any]]:
    results: list[dict[str, Any]] = []
    # With several GPUs each running run gets one (round robin over the free ones).
    free_gpus = list(range(gpus)) * max(1, -(-max_parallel // gpus)) if gpus > 1 else []
    gpu_of: dict[Future, int | None] = {}
    pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="cvm-bench-run")
    pending: dict[Future, str] = {}
    queue = list(todo)

    def _on_term(signum, frame):  # SIGTERM -> the same clean stop as Ctrl-C
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _on_term) if threading.current_thread() is threading.main_thread() else None
    try:
        while queue or pending:
            while queue and len(pending) < max_parallel:
                s = queue.pop(0)
                bar.running.add(s.run_id)
                gpu = free_gpus.pop(0) if free_gpus else None
                f = pool.submit(execute_run, _bench_record(suite, s), str(out / s.run_id), threads, gpu)
                pending[f], gpu_of[f] = s.run_id, gpu
            finished, _ = wait(list(pending), timeout=1.0, return_when=FIRST_COMPLETED)
            for f in finished:
                pending.pop(f)
                if gpu_of.get(f) is not None:
                    free_gpus.append(gpu_of.pop(f))
                res = f.result()
                results.append(res)
                _record(bar, res)
            bar.refresh()
    except BaseException:
        _terminate_children()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        if old is not None:
            signal.signal(signal.SIGTERM, old)
    return results


def _run_ray(suite: Suite, todo: list[RunSpec], out: Path, address: str, max_parallel: int | None,
             threads: int, bar: _Progress, gpus_per_run: float | None = None) -> list[dict[str, Any]]:
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs Ray: pip install 'cvm-bench[ray]' (ray==2.60.0)") from None
    if not ray.is_initialized():
        if address == "local":  # a private Ray on this machine, never a running cluster
            ray.init(address="local", log_to_driver=False)
        elif address == "auto":
            try:
                ray.init(address="auto", log_to_driver=False)
            except ConnectionError:  # no running cluster: a local Ray on this machine
                ray.init(log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    if gpus_per_run is None:  # a whole GPU per run when the cluster has GPUs (Ray sets CUDA_VISIBLE_DEVICES)
        gpus_per_run = 1.0 if ray.cluster_resources().get("GPU", 0) > 0 else 0.0
    remote = ray.remote(num_cpus=threads, num_gpus=gpus_per_run, max_retries=0)(execute_run)
    limit = max_parallel or len(todo) or 1
    queue = list(todo)
    pending: dict[Any, str] = {}
    results: list[dict[str, Any]] = []
    try:
        while queue or pending:
            while queue and len(pending) < limit:
                s = queue.pop(0)
                bar.running.add(s.run_id)
                pending[remote.remote(_bench_record(suite, s), str(out / s.run_id), threads)] = s.run_id
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                rid = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:  # noqa: BLE001  (a Ray worker died: count the run as failed)
                    res = {"run_id": rid, "status": "failed", "returncode": None, "seconds": 0.0,
                           "log": str(out / rid / LOG_NAME), "log_tail": f"Ray task error: {e}"}
                results.append(res)
                _record(bar, res)
            bar.refresh()
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return results


# ---------------------------------------------------------------------------- child side
def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when the thread that started it exits (no-op elsewhere)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent already died before prctl took effect
        os._exit(1)


def acquire_run_lock(run_dir: str | Path):
    """Take the exclusive, non-blocking ``flock`` on ``RUN_DIR/.lock`` that every trainer of a run holds
    (the runner's workers and ``cvm-bench train``). Returns the open lock file (keep it open while
    training; the lock dies with the process) or None when another process holds it."""
    lock = open(Path(run_dir) / LOCK_NAME, "a+")  # noqa: SIM115  (a lock, not content)
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        return None
    return lock


def worker_main(run_dir: str, request: str | None, threads: int) -> int:
    """Child process: lock the run folder, record bench.json (the request: a file or stdin), train
    (resuming), exit 0 when final.json exists."""
    _die_with_parent()
    d = Path(run_dir)
    lock = acquire_run_lock(d)  # held for the life of the process
    if lock is None:
        print(f"{d}: another process is training this run (lock {d / LOCK_NAME} is held)", flush=True)
        return BUSY_EXIT
    bench = json.loads(Path(request).read_text() if request else sys.stdin.read())
    old_path = d / "bench.json"
    if old_path.exists() and _run_state(d) == "pending":
        # no checkpoint and no final.json: a start that failed before training anything; the
        # (corrected) config now asked for replaces its record instead of being refused
        old_path.unlink()
    if old_path.exists():
        try:
            old = json.loads(old_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            print(f"{old_path}: unreadable ({e}); not touching the run", flush=True)
            return MISMATCH_EXIT
        if old.get("config_hash") != bench["config_hash"]:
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
    from cvm_bench.agents.rundir import checkpoint_paths, train

    cfg = TrainConfig.from_dict(bench["config"])
    ckpts = checkpoint_paths(d)
    print(f"resuming from {ckpts[-1].relative_to(d)}" if ckpts else "starting", flush=True)
    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    final = train(cfg, d, resume=True, progress=False)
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
    p = argparse.ArgumentParser(prog="python -m cvm_bench.suites.runner",
                                description="internal: train one suite run (started by `cvm-bench run`)")
    p.add_argument("--worker", required=True, help="the run folder")
    p.add_argument("--request", default=None, help="a file with the run's bench.json content (default: stdin)")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    return worker_main(a.worker, a.request, a.threads)


if __name__ == "__main__":
    sys.exit(main())
