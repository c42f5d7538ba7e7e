"""`cvm-bench train` end to end on a real ManiSkill task: one subprocess smoke run, bad input, the rules of --resume.

Killing a training process and resuming it exactly is tests/agents/test_determinism.py's (a real SIGKILL,
4 async envs); a torn newest checkpoint and unreadable checkpoints are tests/agents/test_rundir.py's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cvm_bench.agents.config import TrainConfig
from cvm_bench.commands import main
from cvm_bench.training import checkpoint_paths, train

TINY = ["--set", "num_steps=16", "--set", "num_minibatches=2", "--set", "update_epochs=2",
        "--set", "hidden_dim=32", "--set", "hidden_layers=1"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cvm_bench", "train", *args]


SMOKE = ["--task", "PushCube-v1", "--method", "ppo", "--seed", "3", "--steps", "32", "--eval-episodes", "1",
         "--no-progress", *TINY]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """(run directory, finished process) of one real ``python -m cvm_bench train`` (2 iterations)."""
    out = tmp_path_factory.mktemp("train") / "run"
    proc = subprocess.run(_cli(*SMOKE, "--out", str(out)), capture_output=True, text=True, timeout=300,
                          env={**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_train_subprocess_smoke(smoke_run):
    out, proc = smoke_run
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


def test_resume_of_a_finished_run_returns_it_and_changed_flags_are_refused(smoke_run, capsys):
    out, _ = smoke_run
    final = (out / "final.json").read_bytes()
    # resuming a finished run returns it, as it is
    assert main(["train", *SMOKE, "--out", str(out), "--resume"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == json.loads(final)
    assert (out / "final.json").read_bytes() == final
    # flags that differ from the stored config.json are refused, naming the field
    assert main(["train", *SMOKE, "--out", str(out), "--resume", "--set", "gamma=0.5"]) == 2
    err = capsys.readouterr().err
    assert "--resume: the flags differ from" in err and err.strip().endswith("in: gamma"), err
    # starting over an existing run without --resume is refused
    assert main(["train", *SMOKE, "--out", str(out)]) == 2
    assert "already holds a run; pass resume=True (--resume)" in capsys.readouterr().err
    assert (out / "final.json").read_bytes() == final and checkpoint_paths(out)[-1].name == "ckpt_000002.pt"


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
