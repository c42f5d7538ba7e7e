"""The run directory: stated evaluation cost, checkpoint errors by name, fallback past a torn checkpoint."""

from __future__ import annotations

import json

import pytest
import torch

from cvm_bench.agents.config import TrainConfig
from cvm_bench.training import checkpoint_paths, load_checkpoint, train

TIMING = {"time_s", "charts/SPS", "sps", "wall_time_s"}


def _tiny(**kw) -> TrainConfig:
    base = dict(num_envs=1, total_steps=16 * 6, num_steps=16, num_minibatches=2, update_epochs=1, hidden_dim=16,
                hidden_layers=1, tensorboard=False, sim_backend="cpu", checkpoint_every=2, keep_checkpoints=3,
                env_kwargs={"max_episode_steps": 20})
    base.update(kw)
    return TrainConfig.for_task("PushCube-v1", **base)


def _rows(run) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_torn_newest_checkpoint_falls_back_to_the_older_one_exactly(tmp_path, capfd):
    cfg = _tiny()
    run = tmp_path / "run"
    final = train(cfg, run, progress=True)
    err = capfd.readouterr().err
    # the cost of evaluation is stated before training, and evaluation shows a bar
    assert "evaluation: 1 episodes x up to 20 steps = up to 20 env steps, at 3 points of the run" in err
    assert "eval @ it 6" in err
    assert [p.name for p in checkpoint_paths(run)] == ["ckpt_000002.pt", "ckpt_000004.pt", "ckpt_000006.pt"]
    rows = _rows(run)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4, 5, 6]
    assert [r["iteration"] for r in rows if "eval/return" in r] == [2, 4, 6]  # eval_every 0: about 4 per run (every 2)
    assert all(k in final for k in rows[-1] if k.startswith(("intrinsic/", "eval/")))
    # a kill tore the newest checkpoint before final.json was written
    (run / "final.json").unlink()
    newest = checkpoint_paths(run)[-1]
    newest.write_bytes(newest.read_bytes()[:200])
    with pytest.warns(UserWarning, match="ckpt_000006.pt is truncated.*resuming from the older ckpt_000004.pt"):
        again = train(cfg, run, resume=True, progress=False)
    assert _rows(run) == rows
    assert {k: v for k, v in again.items() if k not in TIMING} == {k: v for k, v in final.items() if k not in TIMING}


def test_checkpoint_errors_name_the_file(tmp_path):
    foreign = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(ValueError, match=r"weights\.pt is not a cvm-bench training checkpoint"):
        load_checkpoint(foreign)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"junk\.pt is truncated or not a checkpoint"):
        load_checkpoint(junk)
    # every checkpoint of a run unreadable: one error naming them all
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("ckpt_000002.pt", "ckpt_000004.pt"):
        (run / "checkpoints" / name).write_bytes(b"torn")
    with pytest.raises(ValueError, match="ckpt_000004.pt is truncated.*ckpt_000002.pt is truncated"):
        train(_tiny(), run, resume=True, progress=False)
