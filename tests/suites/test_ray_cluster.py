"""The distributed path under a fault: a real two-node Ray cluster on this machine, a raylet killed mid-suite.

The head node and a second node (its own node IP, 127.0.0.2) are started with ``ray start --block``
in their own process groups, so the finalizer stops exactly this cluster (and never another Ray
on a shared machine), whatever happened. ``cvm-bench run SUITE --ray auto`` finds the cluster
through ``RAY_ADDRESS``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import pytest

from cvm_bench.suites import results
from cvm_bench.suites.suite import load_suite

RAY = str(Path(sys.executable).with_name("ray"))
SUITE = """
name = "ray2"
tasks = ["PushCube-v1"]
methods = ["ppo"]
seeds = [0, 1, 2]
steps = 384

[defaults]
num_envs = 1
num_steps = 16
num_minibatches = 2
update_epochs = 1
hidden_dim = 16
hidden_layers = 1
eval_episodes = 0
checkpoint_every = 1
tensorboard = false
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(log: Path, text: str, proc: subprocess.Popen, timeout: float = 120) -> str:
    deadline = time.time() + timeout
    while time.time() < deadline:
        body = log.read_text(errors="replace") if log.exists() else ""
        if text in body:
            return body
        assert proc.poll() is None, f"ray start exited ({proc.returncode}):\n{body[-3000:]}"
        time.sleep(0.5)
    raise AssertionError(f"{text!r} not in {log} after {timeout}s:\n{body[-3000:]}")


@pytest.fixture
def ray_cluster():
    """(address, node-2 `ray start` process, env) of a fresh two-node cluster; stopped at the end, always."""
    ray_tmp = Path(tempfile.mkdtemp(prefix="cvr", dir="/tmp"))  # short: Ray's socket paths must stay < 108 bytes
    env = {**os.environ, "RAY_AUTH_MODE": "disabled", "RAY_USAGE_STATS_ENABLED": "0",
           "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1",
           # notice the dead node within seconds instead of Ray's default ~30 s (keeps the test short)
           "RAY_health_check_period_ms": "500", "RAY_health_check_timeout_ms": "500",
           "RAY_health_check_failure_threshold": "3"}
    env.pop("RAY_ADDRESS", None)
    common = ["--num-cpus", "1", "--object-store-memory", str(80 * 2**20), "--block"]
    procs: list[subprocess.Popen] = []
    try:
        head_log = ray_tmp / "head.log"
        procs.append(subprocess.Popen(
            [RAY, "start", "--head", "--port", str(_free_port()), "--include-dashboard", "false",
             "--temp-dir", str(ray_tmp), "--disable-usage-stats", *common],
            stdout=open(head_log, "w"), stderr=subprocess.STDOUT, env=env, start_new_session=True))
        body = _wait_for(head_log, "Ray runtime started", procs[0])
        address = re.search(r"ray start --address='([^']+)'", body).group(1)
        node2_log = ray_tmp / "node2.log"
        procs.append(subprocess.Popen(
            [RAY, "start", "--address", address, "--node-ip-address", "127.0.0.2", *common],
            stdout=open(node2_log, "w"), stderr=subprocess.STDOUT, env=env, start_new_session=True))
        _wait_for(node2_log, "Ray runtime started", procs[1])
        yield address, procs[1], {**env, "RAY_ADDRESS": address}
    finally:
        for p in procs:  # every Ray process of this cluster is in one of these process groups
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=30)
        for proc in psutil.process_iter(["pid", "cmdline"]):  # stragglers that left the group: by session dir
            if str(ray_tmp) in " ".join(proc.info["cmdline"] or []):
                try:
                    proc.kill()
                except psutil.NoSuchProcess:
                    pass
        shutil.rmtree(ray_tmp, ignore_errors=True)


def _raylet_of(ray_start: subprocess.Popen) -> psutil.Process:
    kids = psutil.Process(ray_start.pid).children(recursive=True)
    return next(k for k in kids if k.name() == "raylet")


def _summary(stdout: str) -> dict:
    """The runner's summary: the last stdout line that is its JSON object (Ray may print after it)."""
    for line in reversed(stdout.strip().splitlines()):
        if line.startswith('{"suite"'):
            return json.loads(line)
    raise AssertionError(f"no summary line in:\n{stdout[-3000:]}")


def _runner_pid(run_dir: Path) -> int | None:
    try:
        pids = re.findall(r"runner pid (\d+) starts", (run_dir / "runner.log").read_text())
    except OSError:
        return None
    return int(pids[-1]) if pids else None


@pytest.mark.slow
def test_killed_raylet_then_rerun_finishes_every_run_once(ray_cluster, tmp_path):
    address, node2, env = ray_cluster
    suite_file = tmp_path / "ray2.toml"
    suite_file.write_text(SUITE)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cvm_bench", "run", str(suite_file), "--out", str(out), "--ray", "auto",
           "--no-progress"]
    run_ids = [s.run_id for s in load_suite(suite_file).runs()]
    raylet = _raylet_of(node2)
    runner = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    victim, deadline = None, time.time() + 240
    try:
        while victim is None and time.time() < deadline and runner.poll() is None:
            on_node2 = {c.pid for c in raylet.children(recursive=True)}
            for r in run_ids:  # a run training on node 2 that has checkpointed but not finished
                d = out / r
                if (_runner_pid(d) in on_node2 and list((d / "checkpoints").glob("ckpt_*.pt"))
                        and not (d / "final.json").exists()):
                    victim = r
                    break
            time.sleep(0.1)
        assert victim is not None, "no run reached a checkpoint on node 2"
        # node 2 dies, as a machine does: its raylet and every process under it (the Ray worker and
        # the run's training process) at once. Killing the raylet alone leaves the worker alive until
        # it notices, long enough for a tiny run to finish and write final.json (seen in CI).
        doomed = [raylet, *raylet.children(recursive=True)]
        for proc in doomed:
            try:
                proc.kill()
            except psutil.NoSuchProcess:
                pass
        t_kill = time.time()
        so, se = runner.communicate(timeout=300)
        print(f"first pass ended {time.time() - t_kill:.1f}s after the kill")
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
    first = _summary(so)
    assert victim in first["failed"], (first, se[-3000:])
    assert not (out / victim / "final.json").exists()
    finished_before = {r: (out / r / "final.json").stat().st_mtime_ns for r in run_ids
                       if (out / r / "final.json").exists()}
    # the same command again, on what is left of the cluster
    t0 = time.time()
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=400)
    print(f"second pass {time.time() - t0:.1f}s")
    assert again.returncode == 0, again.stderr[-3000:]
    second = _summary(again.stdout)
    assert second["done"] == len(run_ids) - len(finished_before) and not second["failed"]
    assert second["skipped"] == len(finished_before)
    loaded = results.load_runs(out)
    assert not loaded.errors and not loaded.unfinished and len(loaded.finished) == len(run_ids)
    for r in run_ids:
        if r in finished_before:  # not redone
            assert (out / r / "final.json").stat().st_mtime_ns == finished_before[r]
        log = (out / r / "runner.log").read_text()
        trains = log.count("\nstarting\n") + log.count("\nresuming from")
        assert trains == (2 if r == victim else 1), f"{r} trained {trains} times:\n{log}"
        rows = [json.loads(line) for line in (out / r / "metrics.jsonl").read_text().splitlines()]
        assert [row["iteration"] for row in rows] == list(range(1, 25)), r  # nothing lost, nothing twice
    assert "resuming from checkpoints/ckpt_" in (out / victim / "runner.log").read_text()
