"""`cvm-bench train --regime offline` end to end, in this process: run directory, metrics schema, exact --resume,
the offline flags' errors. (`cvm-bench train`'s one real subprocess run is tests/agents/test_train_cli.py's.)"""

import json

import pytest

from cvm_bench.commands import main

TIMING = {"time_s", "charts/SPS", "sps", "wall_time_s", "offline/bonus_fit_s"}


def _train(dataset, out, *extra):
    argv = ["train", "--task", "CVM-Grasp-v1", "--method", "cvm", "--regime", "offline", "--dataset", str(dataset),
            "--steps", "40", "--seed", "3", "--out", str(out), "--eval-episodes", "1", "--checkpoint-every", "1",
            "--no-progress", "--set", "num_steps=10", "--set", "eval_every=2", "--set", "keep_checkpoints=10",
            "--set", 'offline_kwargs={"bonus_updates": 2, "hidden": [32, 32], "batch_size": 32}', *extra]
    assert main(argv) == 0


def _rows(run):
    return [{k: v for k, v in json.loads(line).items() if k not in TIMING}
            for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_offline_run_directory_and_exact_resume(grasp_dataset, tmp_path, capsys):
    ref = tmp_path / "ref"
    _train(grasp_dataset, ref)
    config = json.loads((ref / "config.json").read_text())
    assert config["regime"] == "offline" and config["dataset"] == str(grasp_dataset)
    assert config["env_kwargs"]["control_mode"] == "pd_joint_pos"  # taken from the dataset
    rows = _rows(ref)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and rows[-1]["env_steps"] == 40  # gradient updates
    for k in ("offline/critic_loss", "offline/actor_loss", "offline/bc_loss", "offline/alpha", "intrinsic/logdet"):
        assert isinstance(rows[-1][k], float), k
    assert "eval/success_once" in rows[1] and "eval/success_once" in rows[3] and "eval/success_once" not in rows[0]
    final = json.loads((ref / "final.json").read_text())
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == final
    assert final["env_steps"] == 40 and final["success_rate"] == rows[-1]["eval/success_once"]
    assert any((ref / "tb").iterdir())

    # interrupted after iteration 2: the newer checkpoints and final.json are gone
    run = tmp_path / "run"
    _train(grasp_dataset, run)
    (run / "final.json").unlink()
    for ckpt in sorted((run / "checkpoints").glob("ckpt_*.pt"))[2:]:
        ckpt.unlink()
    _train(grasp_dataset, run, "--resume")
    assert _rows(run) == rows
    again = {k: v for k, v in json.loads((run / "final.json").read_text()).items() if k not in TIMING}
    assert again == {k: v for k, v in final.items() if k not in TIMING}


def test_offline_flags_are_checked(grasp_dataset, tmp_path, capsys):
    base = ["train", "--method", "ppo", "--steps", "10", "--out", str(tmp_path / "x")]
    cases = [
        (["--task", "CVM-Grasp-v1", "--regime", "offline"], "needs --dataset"),
        (["--task", "CVM-Handover-v1", "--regime", "offline", "--dataset", str(grasp_dataset)], "is of CVM-Grasp-v1"),
        (["--task", "CVM-Grasp-v1", "--regime", "offline", "--dataset", str(tmp_path)], "not a dataset directory"),
        (["--task", "CVM-Grasp-v1", "--regime", "offline", "--dataset", str(grasp_dataset),
          "--set", 'offline_kwargs={"dataset_noise": 2}'], "offline_kwargs['dataset_noise'] must be a number in [0, 1], got 2"),
    ]
    for args, match in cases:
        assert main(base + args) == 2, args
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("kwargs, match", [
    ({"actor_lr": "fast"}, r"offline_kwargs\['actor_lr'\] must be float, got 'fast'"),
    ({"batch_size": 2.5}, r"offline_kwargs\['batch_size'\] must be int, got 2.5"),
    ({"q_normalize": 1}, r"offline_kwargs\['q_normalize'\] must be bool, got 1"),
    ({"hidden": [64, "x"]}, r"offline_kwargs\['hidden'\] must be a non-empty list of ints >= 1"),
    ({"tau": float("nan")}, r"offline_kwargs\['tau'\] must be finite"),
    ({"bonus_updates": -1}, r"offline_kwargs\['bonus_updates'\] must be an int >= 0, got -1"),
    ({"actor_learning_rate": 1e-3}, r"unknown offline_kwargs key\(s\) \['actor_learning_rate'\]; valid keys: algo"),
])
def test_offline_kwargs_are_checked_before_any_dataset_is_collected(tmp_path, monkeypatch, kwargs, match):
    """A wrongly typed or unknown offline_kwargs value: a named error from train() before the "auto" dataset of
    the run is collected (the cache stays empty)."""
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.training import train

    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path / "cache"))
    cfg = TrainConfig(task="CVM-Grasp-v1", method="sac+bc", regime="offline", dataset="auto", total_steps=10,
                      num_steps=10, offline_kwargs=kwargs)
    with pytest.raises(ValueError, match=match):
        train(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "cache").exists()


def test_an_auto_dataset_in_an_obs_mode_collect_cannot_record_is_refused_before_anything_runs(tmp_path, monkeypatch):
    """``egocentric`` exists on the torch simulator only: an offline run (or a suite, which validates its runs the
    same way) on the ManiSkill sim with an "auto" dataset in it is refused up front, naming the valid modes,
    instead of failing at collection; on the torch simulator the dataset is collected there."""
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.training import train
    from cvm_bench.training.trainer import check_regime_inputs

    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path / "cache"))
    kw = dict(task="CVM-RoomCoverage-Easy-v1", method="sac+bc", regime="offline", dataset="auto", total_steps=10,
              num_steps=10, obs_mode="egocentric")
    with pytest.raises(ValueError, match=r"obs_mode='egocentric'; valid values for a dataset on the cpu backend: "
                                         r"state, rgb, depth, rgbd$"):
        train(TrainConfig(**kw, sim_backend="cpu"), tmp_path / "run", progress=False)
    assert not (tmp_path / "cache").exists()
    check_regime_inputs(TrainConfig(**kw, sim_backend="torch"))  # the torch simulator records it


@pytest.mark.slow  # a real collection, training and evaluation (CI: `make test-slow`)
def test_an_offline_run_on_the_torch_simulator_collects_trains_and_evaluates_there(tmp_path, monkeypatch):
    """sim_backend="torch" with an "auto" dataset: the demos are collected on the torch simulator in its
    egocentric mode, and the run (discrete SAC+BC) trains on them and evaluates on the same simulator."""
    import json

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.training import train

    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path / "cache"))
    cfg = TrainConfig(task="CVM-RoomCoverage-Easy-v1", method="sac+bc", regime="offline", dataset="auto",
                      sim_backend="torch", device="cpu", obs_mode="egocentric", total_steps=20, num_steps=10,
                      eval_episodes=1, env_kwargs={"control_mode": "se2_discrete", "layout_seed": 0,
                                                   "max_episode_steps": 30},
                      offline_kwargs={"dataset_episodes": 2, "batch_size": 16})
    train(cfg, tmp_path / "run", progress=False)
    (card,) = [json.loads(p.read_text()) for p in (tmp_path / "cache").rglob("card.json")]
    assert card["obs_mode"] == "egocentric" and card["env_kwargs"]["sim_backend"] == "torch"
    final = json.loads((tmp_path / "run" / "final.json").read_text())
    assert final["eval/episodes"] == 1
