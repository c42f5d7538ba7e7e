"""`cvm-bench train` end to end on a real ManiSkill task: smoke run, bad input, SIGKILL + resume."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.rundir import checkpoint_paths, train
from cvm_bench.commands import main

TINY = ["--set", "num_steps=16", "--set", "num_minibatches=2", "--set", "update_epochs=2",
        "--set", "hidden_dim=32", "--set", "hidden_layers=1"]
VOLATILE = {"time_s", "charts/SPS", "sps", "wall_time_s"}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cvm_bench", "train", *args]


def test_train_subprocess_smoke(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        _cli("--task", "PushCube-v1", "--method", "ppo", "--seed", "3", "--steps", "32", "--out", str(out),
             "--eval-episodes", "1", "--no-progress", *TINY),
        capture_output=True, text=True, timeout=300, env={**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    final = json.loads((out / "final.json").read_text())
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == final
    for key in ("task", "method", "seed", "total_steps", "env_steps", "success_rate", "success_at_end", "coverage",
                "return", "sps", "wall_time_s", "intrinsic/bonus_mean", "eval/success_once", "config_hash"):
        assert key in final, key
    assert final["env_steps"] == 32 and final["task"] == "PushCube-v1" and final["coverage"] is None
    assert final["success_rate"] in (0.0, 1.0) and final["sps"] > 0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and rows[-1]["env_steps"] == 32
    for key in ("charts/SPS", "train/return", "train/success_once", "intrinsic/bonus_mean", "losses/policy_loss",
                "eval/success_once"):
        assert key in rows[-1], key
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 3 and config["num_steps"] == 16 and "versions" in config and "hardware" in config
    assert TrainConfig.from_dict({k: v for k, v in config.items() if k in TrainConfig.field_names()}).config_hash() \
        == final["config_hash"]
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    assert checkpoint_paths(out)[-1].name == "ckpt_000002.pt"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "PushCub-v1", "--steps", "10"], "unknown task 'PushCub-v1'. Did you mean 'PushCube-v1'"),
        (["--task", "PushCube-v1", "--method", "cvn", "--steps", "10"], "unknown method 'cvn'. Did you mean 'cvm'?"),
        (["--task", "PushCube-v1", "--steps", "10", "--set", "lr=1"], "unknown TrainConfig key"),
    ],
)
def test_bad_input_is_a_clear_error(args, message, capsys, tmp_path):
    assert main(["train", *args, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err


def _rows(run_dir):
    return [{k: v for k, v in json.loads(line).items() if k not in VOLATILE}
            for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    steps, every = 16 * 10, 2
    args = ["--task", "PushCube-v1", "--seed", "5", "--steps", str(steps), "--checkpoint-every", str(every),
            "--eval-episodes", "1", "--no-progress", *TINY]
    # the uninterrupted reference run, in this process
    ref = tmp_path / "ref"
    assert main(["train", *args, "--out", str(ref)]) == 0
    # the same run in a child process, SIGKILLed once its second checkpoint exists
    run = tmp_path / "killed"
    child = subprocess.Popen(_cli(*args, "--out", str(run)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"})
    deadline = time.time() + 240
    while time.time() < deadline and child.poll() is None:
        if (run / "checkpoints" / "ckpt_000004.pt").exists():
            break
        time.sleep(0.01)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert not (run / "final.json").exists(), "the child finished before it could be killed"
    assert checkpoint_paths(run), "the child was killed before its first checkpoint"
    killed_rows = len((run / "metrics.jsonl").read_text().splitlines())
    # resume to the end
    assert main(["train", *args, "--out", str(run), "--resume"]) == 0
    assert _rows(run) == _rows(ref), f"resumed after {killed_rows} logged iterations"
    f_ref = {k: v for k, v in json.loads((ref / "final.json").read_text()).items() if k not in VOLATILE}
    f_run = {k: v for k, v in json.loads((run / "final.json").read_text()).items() if k not in VOLATILE}
    assert f_run == f_ref
    # resuming a finished run returns it; changed flags are refused
    assert main(["train", *args, "--out", str(run), "--resume"]) == 0
    assert main(["train", *args, "--out", str(run), "--resume", "--set", "gamma=0.5"]) == 2
    # starting over an existing run without --resume is refused
    assert main(["train", *args, "--out", str(run)]) == 2


def test_truncated_checkpoint_is_a_clear_cli_error(tmp_path, capsys):
    cfg = TrainConfig.for_task("PushCube-v1", total_steps=16, num_steps=16, num_minibatches=2, update_epochs=1,
                               eval_episodes=0, hidden_dim=16, hidden_layers=1, tensorboard=False)
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    (run / "final.json").unlink()
    ckpt = checkpoint_paths(run)[-1]
    ckpt.write_bytes(ckpt.read_bytes()[:100])
    with pytest.raises(ValueError, match="truncated or not a checkpoint"):
        train(cfg, run, resume=True, progress=False)


def test_truncated_newest_checkpoint_falls_back_to_the_previous_one(tmp_path):
    cfg = TrainConfig.for_task("PushCube-v1", total_steps=48, num_steps=16, num_minibatches=2, update_epochs=1,
                               eval_episodes=0, hidden_dim=16, hidden_layers=1, tensorboard=False,
                               checkpoint_every=1, keep_checkpoints=2)
    run = tmp_path / "run"
    ref = train(cfg, run, progress=False)
    (run / "final.json").unlink()
    older, newest = checkpoint_paths(run)[-2:]
    newest.write_bytes(newest.read_bytes()[:100])
    with pytest.warns(UserWarning, match=rf"{newest.name}.*resuming from the older {older.name}"):
        final = train(cfg, run, resume=True, progress=False)
    assert final["env_steps"] == ref["env_steps"] == 48


def test_resume_takes_the_runners_run_lock(tmp_path, capsys):
    from cvm_bench.suites.runner import acquire_run_lock

    run = tmp_path / "run"
    run.mkdir()
    held = acquire_run_lock(run)  # as a suite runner's worker holds it while training
    try:
        args = ["train", "--task", "PushCube-v1", "--steps", "16", "--out", str(run), "--no-progress", *TINY]
        assert main([*args, "--resume"]) == 2
        assert "another process is training this run" in capsys.readouterr().err
        assert not (run / "config.json").exists()
    finally:
        held.close()


@pytest.mark.gpu
def test_gpu_batch_trains_on_device(tmp_path):
    """physx_cuda: one ManiSkill batch of 64 envs, rollouts and networks on cuda."""
    cfg = TrainConfig.for_task("PushCube-v1", sim_backend="physx_cuda", num_envs=64, total_steps=64 * 16 * 4,
                               num_steps=16, eval_episodes=64, tensorboard=False)
    final = train(cfg, tmp_path / "gpu", progress=False)
    assert final["env_steps"] == 64 * 16 * 4 and 0.0 <= final["success_rate"] <= 1.0
    rows = [json.loads(line) for line in (tmp_path / "gpu" / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["train/episodes"] for r in rows) >= 64  # 50-step episodes: every env finished one
