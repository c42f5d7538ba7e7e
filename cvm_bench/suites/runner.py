"""Run a suite: every (task, method, seed) as its own training process; locally or on Ray; resumable.

Each run is a child process (``suites/worker.py``: ``python -m cvm_bench.suites.worker RUN_DIR``)
that trains ``bench.json``'s config with the trainer's ``train(..., resume=True)``. That gives

- isolation: a crashing run (or a simulator segfault) fails only itself;
- resume: a finished run (``final.json``) is skipped, an interrupted one
  continues from its newest checkpoint (the trainer's resume is exact on CPU);
- kill-safety: every file of a run is written atomically by the trainer, and a
  child dies with its parent (``PR_SET_PDEATHSIG``), so killing the runner at
  any moment loses no finished result and leaves no orphan training;
- no collisions: the child holds an exclusive ``flock`` on ``RUN_DIR/.lock``
  while it trains (``suites/lock.py``), so a second runner on the same folder
  skips that run (reported as ``busy``) instead of writing into it;
- no mixing: a folder that holds a run of another config is refused, before
  anything starts (:func:`check_existing`) and again by the child (its own check
  under the lock).

The child's exit code is the run's outcome: 0 done; ``ALREADY_DONE_EXIT`` (76) another runner
finished it first (counted as skipped); ``BUSY_EXIT`` (75) another process holds its lock (busy);
``MISMATCH_EXIT`` (3) the folder holds another config's run, or anything else: failed (the summary
names the run's log, ``RUN_DIR/runner.log``).

One loop (:func:`_drive`) keeps the runs going, whoever executes them: locally a thread pool keeps
``max_parallel`` children running (:class:`_LocalPool`); with ``--ray`` the same ``execute_run``
function is a ``ray.remote`` task (:class:`_RayPool`: Ray schedules it on any node; the output folder
must then be on storage every node sees).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from cvm_bench.agents.config import canonical_hash
from cvm_bench.io import atomic_write_json
from cvm_bench.suites.lock import BUSY_EXIT, LOCK_NAME, acquire_run_lock
from cvm_bench.suites.suite import RunSpec, Suite, same_run_request
from cvm_bench.suites.worker import (
    ALREADY_DONE_EXIT,
    LOG_NAME,
    MISMATCH_EXIT,
    USAGE_NAME,
    execute_run,
    run_state,
    terminate_children,
)

__all__ = [  # the parent's API, and the lock's and the worker's names callers imported from here
    "ALREADY_DONE_EXIT", "BUSY_EXIT", "LOCK_NAME", "LOG_NAME", "MISMATCH_EXIT", "USAGE_NAME", "acquire_run_lock",
    "check_cpu_sized", "check_existing", "cuda_device_count", "default_parallel", "execute_run", "run_suite",
]


# ---------------------------------------------------------------------------- checks before a start
def _bench_record(suite: Suite, spec: RunSpec) -> dict[str, Any]:
    return {"suite": suite.name, "entry": spec.entry, "label": spec.label, "run_id": spec.run_id,
            "task": spec.task, "seed": spec.seed, "config": spec.config, "config_hash": spec.config_hash}


def check_existing(suite: Suite, out: Path) -> None:
    """Raise ValueError when a run folder under ``out`` was made by a different config of the same run id."""
    problems = []
    for spec in suite.runs():
        p = out / spec.run_id / "bench.json"
        if not p.exists() or run_state(p.parent) == "pending":
            continue  # nothing trained yet (e.g. a start that failed): the corrected config may take it
        try:
            old = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            problems.append(f"{p}: unreadable ({e})")
            continue
        if not same_run_request(old, {"config_hash": spec.config_hash, "config": spec.config}):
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
    states = {s.run_id: run_state(out / s.run_id) for s in specs}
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
                                           "suite_hash": canonical_hash({s.run_id: s.config for s in specs})})
    t0 = time.perf_counter()
    bar = _Progress(specs, out, finished, progress)
    results: list[dict[str, Any]] = []
    try:
        if ray_address:
            pool: _LocalPool | _RayPool = _RayPool(ray_address, max_parallel, threads, len(todo), gpus_per_run)
        else:
            gpus = cuda_device_count()
            pool = _LocalPool(max_parallel or default_parallel(threads, gpus), threads, gpus)
        with pool:
            results = _drive(suite, todo, out, pool, bar)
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


# ---------------------------------------------------------------------------- the loop
def _record(bar: _Progress, res: dict[str, Any]) -> None:
    rid = res["run_id"]
    bar.running.discard(rid)
    {"done": bar.done, "already-done": bar.done, "busy": bar.busy}.get(res["status"], bar.failed).add(rid)
    bar.refresh()
    if bar.bar is None or bar.bar.disable:  # no bar (not a terminal, e.g. CI logs): one line per run
        print(f"[{len(bar.done)}/{len(bar.specs)}] {res['status']:>12}  {rid}", file=sys.stderr, flush=True)


class _LocalPool:
    """Runs on this machine: ``max_parallel`` threads, each waiting on one child; with several GPUs each
    running run gets one (round robin over the free ones). SIGTERM stops the loop as Ctrl-C does."""

    def __init__(self, max_parallel: int, threads: int, gpus: int = 0):
        self.limit, self.threads = max_parallel, threads
        self.free_gpus = list(range(gpus)) * max(1, -(-max_parallel // gpus)) if gpus > 1 else []
        self.gpu_of: dict[Future, int | None] = {}
        self.pool = ThreadPoolExecutor(max_workers=max_parallel, thread_name_prefix="cvm-bench-run")
        self.old_term = None

    def __enter__(self) -> _LocalPool:
        def _on_term(signum, frame):  # SIGTERM -> the same clean stop as Ctrl-C
            raise KeyboardInterrupt

        if threading.current_thread() is threading.main_thread():
            self.old_term = signal.signal(signal.SIGTERM, _on_term)
        return self

    def submit(self, bench: dict[str, Any], run_dir: str) -> Future:
        gpu = self.free_gpus.pop(0) if self.free_gpus else None
        f = self.pool.submit(execute_run, bench, run_dir, self.threads, gpu)
        self.gpu_of[f] = gpu
        return f

    def ready(self, handles: list[Future], timeout: float) -> list[Future]:
        return list(wait(handles, timeout=timeout, return_when=FIRST_COMPLETED)[0])

    def result(self, f: Future, run_id: str) -> dict[str, Any]:
        gpu = self.gpu_of.pop(f, None)
        if gpu is not None:
            self.free_gpus.append(gpu)
        return f.result()

    def cancel(self, handles: list[Future]) -> None:
        terminate_children()

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)
        if self.old_term is not None:
            signal.signal(signal.SIGTERM, self.old_term)


RAY_CONNECT_TIMEOUT_S = 10.0


def _check_reachable(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """ValueError naming ``address`` unless a TCP connection to its host:port opens within ``timeout`` seconds
    (``HOST:PORT`` or ``ray://HOST:PORT``; the cluster's head node)."""
    import socket

    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"--ray {address!r}: expected HOST:PORT (a running cluster's head, e.g. 127.0.0.1:6379), "
                         f"ray://HOST:PORT, 'auto' or 'local'")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as e:
        raise ValueError(f"--ray {address!r}: no Ray cluster reachable there within {timeout:g} s "
                         f"({e.strerror or e}); start one with `ray start --head`, or pass --ray local") from None


class _RayPool:
    """Runs on a Ray cluster: ``execute_run`` as a remote task with ``threads`` CPUs and ``gpus_per_run`` GPUs
    (default: a whole GPU when the cluster has GPUs; Ray sets CUDA_VISIBLE_DEVICES)."""

    def __init__(self, address: str, max_parallel: int | None, threads: int, runs: int,
                 gpus_per_run: float | None = None):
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
                _check_reachable(address)  # Ray itself retries an unreachable address for minutes, silently
                ray.init(address=address, log_to_driver=False)
        if gpus_per_run is None:
            gpus_per_run = 1.0 if ray.cluster_resources().get("GPU", 0) > 0 else 0.0
        self.ray, self.threads, self.out_of = ray, threads, {}
        self.remote = ray.remote(num_cpus=threads, num_gpus=gpus_per_run, max_retries=0)(execute_run)
        self.limit = max_parallel or runs or 1

    def __enter__(self) -> _RayPool:
        return self

    def submit(self, bench: dict[str, Any], run_dir: str) -> Any:
        ref = self.remote.remote(bench, run_dir, self.threads)
        self.out_of[ref] = run_dir
        return ref

    def ready(self, handles: list[Any], timeout: float) -> list[Any]:
        return self.ray.wait(handles, num_returns=1, timeout=timeout)[0]

    def result(self, ref: Any, run_id: str) -> dict[str, Any]:
        run_dir = self.out_of.pop(ref)
        try:
            return self.ray.get(ref)
        except Exception as e:  # noqa: BLE001  (a Ray worker died: count the run as failed)
            return {"run_id": run_id, "status": "failed", "returncode": None, "seconds": 0.0,
                    "log": str(Path(run_dir) / LOG_NAME), "log_tail": f"Ray task error: {e}"}

    def cancel(self, handles: list[Any]) -> None:
        for ref in handles:
            self.ray.cancel(ref, force=True)

    def __exit__(self, *exc) -> None:
        pass


def _drive(suite: Suite, todo: list[RunSpec], out: Path, pool: _LocalPool | _RayPool,
           bar: _Progress) -> list[dict[str, Any]]:
    """Keep ``pool.limit`` runs of ``todo`` going until every one has its result (the one loop of both
    pools). On any exception (Ctrl-C, SIGTERM) the running ones are stopped before it propagates."""
    queue, pending, results = list(todo), {}, []
    try:
        while queue or pending:
            while queue and len(pending) < pool.limit:
                s = queue.pop(0)
                bar.running.add(s.run_id)
                pending[pool.submit(_bench_record(suite, s), str(out / s.run_id))] = s.run_id
            for handle in pool.ready(list(pending), 1.0):
                res = pool.result(handle, pending.pop(handle))
                results.append(res)
                _record(bar, res)
            bar.refresh()
    except BaseException:
        pool.cancel(list(pending))
        raise
    return results
