"""`cvm-bench run` end to end with real (tiny) training runs: killed, rerun by two runners at once, resumed.

One module-scoped suite (1 task x 2 methods x 2 seeds, on the torch simulator: the runner is the same for
both backends, and its workers start in a second instead of SAPIEN's ten) is shared by the tests
that read its results (leaderboard, report, coverage maps), so the real runs are
paid for once. That a resumed run equals an uninterrupted one is the trainer's promise, tested once
with a real SIGKILL in tests/agents/test_determinism.py; here, that the runner resumes (never restarts
or redoes) a killed run.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cvm_bench.commands import main
from cvm_bench.suites import results
from cvm_bench.suites.runner import LOCK_NAME
from cvm_bench.suites.suite import load_suite

TASK = "CVM-RoomCoverage-Easy-v1"
METHODS = ("ppo", "rnd")
SUITE = f"""
name = "smoke"
tasks = ["{TASK}"]
methods = {json.dumps(list(METHODS))}
seeds = [0, 1]
steps = 100

[defaults]
sim_backend = "torch"
torch_threads = 1
num_envs = 2
num_steps = 25
eval_episodes = 1
checkpoint_every = 1
tensorboard = false
env_kwargs = {{ max_episode_steps = 40 }}
"""


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cvm_bench", *args]


def _lock_is_free(run_dir: Path) -> bool:
    with open(run_dir / LOCK_NAME, "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
        return True


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """Run the suite, SIGKILL the runner mid-run, rerun it with two runners at once. Returns facts to check."""
    tmp = tmp_path_factory.mktemp("suite")
    suite_file = tmp / "smoke.toml"
    suite_file.write_text(SUITE)
    out = tmp / "out"
    env = dict(os.environ, MS_SKIP_ASSET_DOWNLOAD_PROMPT="1")
    runner = subprocess.Popen(_cli("run", str(suite_file), "--out", str(out), "--max-parallel", "1"),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, start_new_session=True)
    run_ids = [s.run_id for s in load_suite(suite_file).runs()]
    # Kill once one run has finished and the next one has written a checkpoint.
    deadline = time.time() + 400
    killed_in = None
    while time.time() < deadline and runner.poll() is None:
        done = [r for r in run_ids if (out / r / "final.json").exists()]
        busy = [r for r in run_ids if r not in done and list((out / r / "checkpoints").glob("ckpt_*.pt"))]
        if done and busy:
            killed_in = busy[0]
            break
        time.sleep(0.2)
    os.kill(runner.pid, signal.SIGKILL)  # the worst case: no chance to clean up
    so, se = runner.communicate()
    assert killed_in is not None, f"the runner never reached a kill point: {so[-2000:]} {se[-2000:]}"
    assert not list(out.glob("*/.request*")) and not list(out.glob("*/.*.tmp")), "stale files after SIGKILL"
    t_kill = time.time()
    while not _lock_is_free(out / killed_in):  # the child training process dies with its parent
        assert time.time() - t_kill < 20, "the training child outlived the killed runner"
        time.sleep(0.1)
    finished_before = {r: ((out / r / "final.json").read_bytes(), (out / r / "final.json").stat().st_mtime_ns)
                       for r in run_ids if (out / r / "final.json").exists()}
    assert killed_in not in finished_before
    # Two runners on the same folder at once: one on a (private) local Ray, one with the process pool.
    procs = [subprocess.Popen(_cli("run", str(suite_file), "--out", str(out), "--max-parallel", "1", *extra),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for extra in (["--ray", "local"], [])]
    try:
        outputs = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:  # never leave a runner (or its Ray) behind
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
    for p, (_, se) in zip(procs, outputs):
        assert p.returncode == 0, se[-3000:]
    return {"out": out, "run_ids": run_ids, "killed_in": killed_in, "finished_before": finished_before,
            "summaries": [_last_json(so) for so, _ in outputs], "suite_file": suite_file}


def test_kill_and_rerun_loses_nothing_and_redoes_nothing(suite_run, capsys):
    out, run_ids = suite_run["out"], suite_run["run_ids"]
    for r, (data, mtime) in suite_run["finished_before"].items():  # finished runs are not redone
        assert (out / r / "final.json").read_bytes() == data
        assert (out / r / "final.json").stat().st_mtime_ns == mtime
    loaded = results.load_runs(out)
    assert not loaded.errors and len(loaded.finished) == len(run_ids) and not loaded.unfinished
    n_pending = len(run_ids) - len(suite_run["finished_before"])
    a, b = suite_run["summaries"]
    assert a["done"] + b["done"] == n_pending  # every pending run trained by exactly one runner
    assert a["skipped"] + a["done"] + len(a["busy"]) == len(run_ids) and not a["failed"] and not b["failed"]
    for r in run_ids:
        log = (out / r / "runner.log").read_text()
        trained = log.count("\nstarting\n") + log.count("resuming from")
        expected = 2 if r == suite_run["killed_in"] else 1
        assert trained == expected, f"{r} trained {trained} times:\n{log}"
    assert "resuming from checkpoints/ckpt_" in (out / suite_run["killed_in"] / "runner.log").read_text()
    # A third run of the suite has nothing to do.
    assert main(["run", str(suite_run["suite_file"]), "--out", str(out), "--no-progress"]) == 0
    assert _last_json(capsys.readouterr().out)["skipped"] == len(run_ids)


def test_leaderboard_of_the_real_runs(suite_run, capsys):
    assert main(["leaderboard", str(suite_run["out"]), "--format", "csv"]) == 0
    rows = [line.split(",") for line in capsys.readouterr().out.strip().splitlines()[1:]]
    # table, rank, method, sim, column, mean, std, sem, n, unit
    success = [r for r in rows if r[0].startswith("success") and r[4] != "Average"]
    assert sorted(r[2] for r in success) == sorted(METHODS) and all(r[8] == "2" for r in success)
    finals = [json.loads((suite_run["out"] / r / "final.json").read_text()) for r in suite_run["run_ids"]]
    for m in METHODS:
        vals = [100 * f["success_rate"] for f in finals if f["method"] == m]
        cell = next(r for r in success if r[2] == m)
        assert float(cell[5]) == pytest.approx(sum(vals) / 2, abs=1e-4)


def test_config_change_in_the_same_folder_is_refused(suite_run, tmp_path, capsys):
    changed = tmp_path / "changed.toml"
    changed.write_text(SUITE.replace("steps = 100", "steps = 150", 1))
    assert main(["run", str(changed), "--out", str(suite_run["out"])]) == 2
    err = capsys.readouterr().err
    assert "different config" in err and "total_steps" in err and "150" in err


def test_coverage_map_of_a_real_evaluation_episode(suite_run, tmp_path, capsys):
    import imageio.v3 as iio
    import numpy as np

    run = suite_run["out"] / suite_run["run_ids"][0]
    png = tmp_path / "map.png"
    assert main(["coverage-map", str(run), "--out", str(png), "--episode", "0", "--gif"]) == 0
    assert "coverage" in capsys.readouterr().out
    img = iio.imread(png)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.shape[0] > 50 and img.shape[1] > 50
    # not blank: several colours (walls, floor, revealed floor, path), not one flat fill
    assert len(np.unique(img.reshape(-1, img.shape[2]), axis=0)) >= 4 and img.std() > 10
    assert png.with_suffix(".gif").stat().st_size > 1000
    assert main(["coverage-map", str(run), "--episode", "9"]) == 2
    err = capsys.readouterr().err
    assert "episode 9 not found" in err and "valid: [0]" in err


def test_report_of_the_real_runs(suite_run, tmp_path, capsys):
    """Every image there and a real picture (the page in a browser is test_report.py's one launch)."""
    from browser import check_report_files

    report = tmp_path / "report"
    assert main(["report", str(suite_run["out"]), "--out", str(report)]) == 0
    assert "2 coverage maps" in capsys.readouterr().out  # one per method (lowest seed)
    page = check_report_files(report / "index.html", set(METHODS))
    assert len(re.findall(r"<figure class=.map.>", page)) == 2


def test_throughput_json(capsys):
    """On the torch simulator (one config field, as `train --set`); bad overrides refused before any run."""
    assert main(["throughput", "--task", TASK, "--methods", "rnd", "--steps", "64", "--num-envs", "4",
                 "--set", "sim_backend=torch", "--set", "num_steps=16", "--json"]) == 0  # one iteration of each
    res = _last_json(capsys.readouterr().out)
    assert res["task"] == TASK and res["steps"] == 64
    assert list(res["methods"]) == ["ppo", "rnd"]  # the baseline is added first
    none, rnd = res["methods"]["ppo"], res["methods"]["rnd"]
    assert none["overhead_pct"] == 0.0 and none["steps_per_s"] > 0 and rnd["steps_per_s"] > 0
    assert rnd["overhead_pct"] == pytest.approx(100 * (1 - rnd["steps_per_s"] / none["steps_per_s"]))
    assert rnd["overhead_cpu_pct"] == pytest.approx(100 * (1 - rnd["steps_per_cpu_s"] / none["steps_per_cpu_s"]))
    assert 0 < none["steps_per_cpu_s"] < 1e6


@pytest.mark.parametrize("argv, named", [
    (["--task", "PushCube-v1", "--set", "sim_backend=torch"], "runs the room-coverage tasks only"),
    (["--task", TASK, "--set", "sim_backend=torhc"], "'torhc'"),
    (["--task", TASK, "--set", "no_such_field=1"], "no_such_field"),
])
def test_throughput_refuses_bad_input_before_running(argv, named, capsys):
    assert main(["throughput", "--methods", "rnd", "--steps", "64", *argv]) == 2
    captured = capsys.readouterr()
    assert named in captured.err and "[1/" not in captured.err  # nothing was started


@pytest.mark.parametrize("address, match", [
    ("127.0.0.1:1", r"--ray '127.0.0.1:1': no Ray cluster reachable there within"),
    ("ray://127.0.0.1:1", r"--ray 'ray://127.0.0.1:1': no Ray cluster reachable there"),
    ("nonsense", r"--ray 'nonsense': expected HOST:PORT"),
])
def test_an_unreachable_ray_address_fails_at_once_naming_it(tmp_path, capsys, address, match):
    """Ray retries an unreachable address for minutes; the runner probes it first (one line, exit 2)."""
    pytest.importorskip("ray")
    assert main(["run", "quick", "--ray", address, "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(match, err[0]), err
    assert not any((tmp_path / "r").glob("*/final.json"))
