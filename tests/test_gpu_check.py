"""benchmarks/gpu_check.py, the one script of the GPU checks: it runs here in its CPU mode and refuses bad parts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow  # the script's every part on the CPU: half a minute (CI runs it in `make test-slow`)
def test_gpu_check_script_runs_on_the_cpu_and_refuses_without_cuda(tmp_path):
    script = [sys.executable, "benchmarks/gpu_check.py"]
    out = subprocess.run([*script, "--cpu", "--parts", "tests,torchsim,coverage", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads((tmp_path / "gpu_check.json").read_text())
    assert summary["coverage"][0]["env_steps_per_s"] > 0 and summary["cpu"] is True
    rows = summary["rows"]
    # the GPU tests by explicit id (collected here: they skip without a GPU), every marked test among them
    tests = [r["name"] for r in rows if r["part"] == "tests"]
    assert tests and all("::" in t for t in tests) and summary["tests"]["collected"] == len(tests)
    assert any(t.startswith("tests/sim/") for t in tests)  # the torch simulator's: what a torch-only machine runs
    # the torch-only part: bonus, env steps per obs mode, training; every speed timed 3 times (the first dropped)
    torch_rows = [r for r in rows if r["part"] == "torchsim"]
    assert {r["name"].split(" N=")[0] for r in torch_rows} >= {"cvm bonus", "env egocentric", "env depth", "train ppo, cvm"}
    assert all(r["ok"] for r in rows), [r for r in rows if not r["ok"]]
    assert all(len(r["result"]["seconds"]) >= 3 for r in torch_rows if r["name"].startswith(("cvm bonus", "env ")))
    junit = (tmp_path / "gpu_check.junit.xml").read_text()
    assert junit.count("<testcase ") == len(rows) and 'failures="0"' in junit
    few = subprocess.run([*script, "--cpu", "--repeats", "2"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert few.returncode == 2 and "--repeats must be >= 3" in few.stderr
    bad = subprocess.run([*script, "--cpu", "--parts", "sim,warp"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "warp" in bad.stderr and "valid parts: tests, sim, coverage, train" in bad.stderr
    if not torch.cuda.is_available():
        gpu = subprocess.run(script, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert gpu.returncode == 2 and "no CUDA device" in gpu.stderr and "--cpu" in gpu.stderr
