"""The divergence guard (cvm_bench/divergence.py, the run loop's check): both trainers stop a diverging run with a
one-line DivergenceError naming the quantity, the iteration and the last good checkpoint, which is kept; the
command line exits 4. Learning rates that diverge, and a bonus that goes non-finite mid-run."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.agents.intrinsic.base import IntrinsicReward
from cvm_bench.agents.intrinsic.registry import register
from cvm_bench.divergence import health_scalars, nonfinite
from cvm_bench.errors import DIVERGED_EXIT, DivergenceError
from cvm_bench.training import checkpoint_paths, train

EASY = "CVM-RoomCoverage-Easy-v1"
TORCH = dict(sim_backend="torch", device="cpu", num_envs=8, num_steps=16, eval_episodes=2,
             env_kwargs={"max_episode_steps": 32}, tensorboard=False)


@register("test-nan-at-3", description="a finite bonus for two iterations, then NaN (a method that breaks)")
class NanAtThree(IntrinsicReward):
    latent_dim = None

    def __init__(self, spec, **kw):
        super().__init__(spec, **kw)
        self.calls = 0

    def compute(self, batch):
        self.calls += 1
        out = torch.full(batch.rewards.shape, 0.1)
        return out * float("nan") if self.calls >= 3 else out

    def state_dict(self):
        return {"calls": self.calls}

    def load_state_dict(self, state):
        self.calls = state["calls"]


def test_the_health_flags_name_what_is_not_finite():
    good, bad = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    with torch.no_grad():
        bad.weight[0, 1] = float("inf")
    flags = health_scalars({"policy": good, "critic": bad}, {"advantages": torch.tensor([1.0, float("nan")]),
                                                           "bonus": torch.zeros(3)})
    host = {k: float(v) for k, v in flags.items()} | {"losses/a": float("nan"), "losses/b": 1.0, "other": float("nan")}
    assert nonfinite(host, ["losses/a", "losses/b", "missing"]) == ["advantages", "losses/a", "critic parameters"]
    assert nonfinite({k: 1.0 for k in flags}, []) == []


def test_online_learning_rate_that_diverges(tmp_path):
    cfg = TrainConfig(task=EASY, method="ppo", total_steps=8 * 16 * 3, learning_rate=1e30, **TORCH)
    with pytest.raises(DivergenceError) as e:
        train(cfg, tmp_path / "run", progress=False)
    msg = str(e.value)
    assert e.value.iteration == 1 and "policy parameters" in msg and "losses/" in msg, msg
    assert "no checkpoint was taken before it" in msg and "\n" not in msg
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == "" and not checkpoint_paths(tmp_path / "run")
    assert not (tmp_path / "run" / "final.json").exists()


def test_a_bonus_that_goes_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "run"
    cfg = TrainConfig(task=EASY, method="test-nan-at-3", total_steps=8 * 16 * 5, checkpoint_every=1,
                      keep_checkpoints=1, **TORCH)
    with pytest.raises(DivergenceError) as e:
        train(cfg, out, progress=False)
    assert e.value.quantity.startswith("bonus") and e.value.iteration == 3
    assert e.value.checkpoint == str(out / "checkpoints" / "ckpt_000002.pt")
    assert [p.name for p in checkpoint_paths(out)] == ["ckpt_000002.pt"]  # not pruned by a diverged one
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2]
    assert all(not any(k.startswith("guard/") for k in r) for r in rows)  # health flags are not logged
    with pytest.raises(DivergenceError, match="iteration 3"):  # a resume replays the same divergence
        train(cfg, out, resume=True, progress=False)


def test_offline_learning_rate_that_diverges(tmp_path):
    from cvm_bench.offline.datasets import collect

    ds = tmp_path / "ds"
    collect(EASY, episodes=2, out_dir=ds, env_kwargs={"max_episode_steps": 20, "layout_seed": 0, "sim_backend": "torch"},
            progress=False)
    from cvm_bench.offline.train import offline_defaults

    cfg = TrainConfig(**offline_defaults(ds), method="sac+bc", regime="offline", dataset=str(ds), total_steps=30,
                      num_steps=10, eval_episodes=1, sim_backend="torch", device="cpu",
                      tensorboard=False, checkpoint_every=1,
                      offline_kwargs={"actor_lr": 1e30, "critic_lr": 1e30, "alpha_lr": 1e30})
    with pytest.raises(DivergenceError) as e:
        train(cfg, tmp_path / "run", progress=False)
    assert "offline/" in str(e.value) or "learner parameters" in str(e.value), str(e.value)
    final = tmp_path / "run" / "final.json"
    assert not final.exists()  # never a final.json of NaNs that looks like a finished run
    # the command line: one line, its own exit code (the fast online case: torch simulator, lr 1e30)
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    env.pop("CVM_BENCH_DEBUG", None)
    r = subprocess.run([sys.executable, "-m", "cvm_bench", "train", "--task", EASY, "--steps", "96", "--num-envs", "2",
                        "--no-progress", "--out", str(tmp_path / "cli"), "--eval-episodes", "1",
                        "--set", "sim_backend=torch", "--set", "learning_rate=1e30", "--set", "num_steps=16",
                        "--set", 'env_kwargs={"max_episode_steps": 12}'],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == DIVERGED_EXIT, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "training diverged at iteration" in lines[0], r.stderr
