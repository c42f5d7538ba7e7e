"""benchmarks/gpu_check.py, the one script of the GPU checks: it runs here in its CPU mode and refuses bad parts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent


def test_gpu_check_script_runs_on_the_cpu_and_refuses_without_cuda(tmp_path):
    script = [sys.executable, "benchmarks/gpu_check.py"]
    out = subprocess.run([*script, "--cpu", "--parts", "coverage", "--out", str(tmp_path)], capture_output=True,
                         text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads((tmp_path / "gpu_check.json").read_text())
    assert summary["coverage"][0]["env_steps_per_s"] > 0 and summary["cpu"] is True
    bad = subprocess.run([*script, "--cpu", "--parts", "sim,warp"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "warp" in bad.stderr and "valid parts: tests, sim, coverage, train" in bad.stderr
    if not torch.cuda.is_available():
        gpu = subprocess.run(script, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert gpu.returncode == 2 and "no CUDA device" in gpu.stderr and "--cpu" in gpu.stderr
