"""Same seed, same numbers on the CPU sim: 2 async envs, evaluation on, SIGKILL + resume, checkpoint cadence.

Every run is a real ``python -m cvm_bench train`` subprocess (as a user runs it) of CVM on
PushCube-v1 with 2 envs in the default vector mode (one spawned process per env). Episodes
(50 steps) span rollouts (16 steps) and checkpoints, and an evaluation episode runs on its own
env, built inside the trainer's process, at each of the 4 evaluations; so a run is only
reproducible when every reset is seeded, evaluation leaves training (and its RNGs) alone, and
checkpoints hold the envs' episodes in progress.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ARGS = ["--task", "PushCube-v1", "--method", "cvm", "--seed", "7", "--steps", str(2 * 16 * 8), "--num-envs", "2",
        "--eval-episodes", "1", "--no-progress",
        "--set", "num_steps=16", "--set", "num_minibatches=2", "--set", "update_epochs=2",
        "--set", "hidden_dim=32", "--set", "hidden_layers=1", "--set", "tensorboard=false",
        "--set", 'method_kwargs={"hidden": 32, "latent_dim": 8, "batch_size": 32}']
TIMING = {"time_s", "charts/SPS", "sps", "wall_time_s"}
ENV = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}


def _start(out: Path, *extra: str) -> subprocess.Popen:
    out.parent.mkdir(parents=True, exist_ok=True)
    log = open(out.parent / f"{out.name}.{len(extra)}.log", "w")  # a file, not a pipe: no pipe-full stalls
    proc = subprocess.Popen([sys.executable, "-m", "cvm_bench", "train", *ARGS, "--out", str(out), *extra],
                            stdout=subprocess.DEVNULL, stderr=log, env=ENV)
    proc.log = log
    return proc


def _finish(proc: subprocess.Popen) -> None:
    try:
        proc.wait(timeout=400)
    finally:
        proc.log.close()
    assert proc.returncode == 0, Path(proc.log.name).read_text()[-3000:]


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def _final(run: Path) -> dict:
    return {k: v for k, v in json.loads((run / "final.json").read_text()).items() if k not in TIMING}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two uninterrupted runs side by side, of the same seed: ``ref`` (~4 checkpoints) and ``every1``
    (--checkpoint-every 1). Equal numbers show both that a run repeats and that the cadence changes nothing
    (two runs that each drew anything unseeded would differ)."""
    root = tmp_path_factory.mktemp("determinism")
    procs = {"ref": _start(root / "ref", "--checkpoint-every", "0"),
             "every1": _start(root / "every1", "--checkpoint-every", "1")}
    for proc in procs.values():
        _finish(proc)
    return {name: root / name for name in procs}


def test_two_runs_with_two_async_envs_and_any_checkpoint_cadence_are_identical(runs):
    ref = _rows(runs["ref"])
    assert [r["iteration"] for r in ref] == list(range(1, 9))
    assert sum(r["train/episodes"] for r in ref) >= 2  # episodes ended (and auto-reset) during training
    assert sum("eval/return" in r for r in ref) == 4  # about 4 evaluations per run
    assert ref[-1]["intrinsic/logdet"] is not None
    assert len(list((runs["every1"] / "checkpoints").glob("ckpt_*.pt"))) == 2  # keep_checkpoints
    assert _rows(runs["every1"]) == ref
    assert _final(runs["every1"]) == _final(runs["ref"])


def test_sigkill_after_first_checkpoint_then_resume_equals_uninterrupted(runs, tmp_path):
    run = tmp_path / "killed"
    child = _start(run, "--checkpoint-every", "0")
    deadline = time.time() + 240
    while time.time() < deadline and child.poll() is None:
        if list((run / "checkpoints").glob("ckpt_*.pt")):
            break
        time.sleep(0.01)
    child.send_signal(signal.SIGKILL)
    child.wait()
    child.log.close()
    assert not (run / "final.json").exists(), "the child finished before it could be killed"
    done = len((run / "metrics.jsonl").read_text().splitlines())
    assert done < 8
    _finish(_start(run, "--checkpoint-every", "0", "--resume"))
    assert _rows(run) == _rows(runs["ref"]), f"resumed after {done} logged iterations"
    assert _final(run) == _final(runs["ref"])
