"""Suite files: built-ins parse, overrides merge in order, malformed files give errors naming file and key."""

from __future__ import annotations

import json

import pytest

from cvm_bench.agents.config import TrainConfig
from cvm_bench.commands import main
from cvm_bench.suites.suite import SuiteError, builtin_suites, load_suite, parse_suite

GOOD = """
name = "t"
tasks = ["A-v1", "B-v1"]
methods = ["ppo", "cvm", "cvm-b"]
seeds = [0, 1]
steps = 500

[defaults]
num_envs = 2
method_kwargs = { beta = 0.5, ridge = 0.1 }

[task_overrides."B-v1"]
num_envs = 3
env_kwargs = { max_episode_steps = 20 }

[method_overrides."cvm-b"]
method = "cvm"
label = "CVM b"
method_kwargs = { beta = 0.9 }
"""


def test_builtin_suites_parse_with_the_documented_shapes():
    assert set(builtin_suites()) >= {"quick", "paper", "ablations", "unsupervised"}
    quick = load_suite("quick")
    assert quick.tasks == ("CVM-RoomCoverage-Easy-v1",)
    assert quick.methods == ("ppo", "cvm", "rnd", "e3b") and len(quick.seeds) >= 4 and quick.steps >= 200_000
    assert all(r.config["sim_backend"] == "torch" and r.config["obs_mode"] == "egocentric" for r in quick.runs())
    pcpu = load_suite("paper-cpu")  # Table 2's navigation columns, Fig. 5's ablations, Fig. 8's reward-free runs
    assert len(pcpu.tasks) == 3 and all(r.config["sim_backend"] == "torch" for r in pcpu.runs())
    assert {"rnd", "rle", "ride", "eme", "e3b", "metra", "hilp", "cvm", "cvm-nopm", "cvm-ld"} <= set(pcpu.methods)
    assert any(r.config.get("reward_free") for r in pcpu.runs()) and not all(r.config.get("reward_free") for r in pcpu.runs())
    paper = load_suite("paper")
    assert len(paper.tasks) == 6 and len(paper.methods) == 9 and len(paper.seeds) == 10
    assert "ppo" in paper.methods  # Table 4's throughput baseline
    assert len(paper.runs()) == 540 and len({r.run_id for r in paper.runs()}) == 540
    unsup = load_suite("unsupervised")
    assert all(r.config["reward_free"] for r in unsup.runs())
    abl = load_suite("ablations")
    labels = {abl.label(m) for m in abl.methods}
    assert "CVM (EMA-free)" in labels and "E3B with PM" in labels and len(labels) == len(abl.methods)
    assert abl.base_method("cvm-beta0.1") == "cvm"
    assert load_suite("quick", steps=7).runs()[0].config["total_steps"] == 7
    bim = load_suite("offline-bimanual")  # the bimanual offline tasks' CPU suite: the chunked learner on solved demos
    assert set(bim.tasks) == {"CVM-Handover-v1", "CVM-TargetedHandover-v1"} and len(bim.runs()) == 12
    for r in bim.runs():
        kw = TrainConfig.from_dict(r.config).offline_kwargs
        assert kw["dataset_only_successes"] is True and kw["action_chunk"] == 8 and kw["bc_weight"] == 20.0
        targeted = r.config["task"] == "CVM-TargetedHandover-v1"  # the target's pose alone in its state
        assert r.config["env_kwargs"] == {"control_mode": "pd_joint_pos", **({"state_objects": "target"} if targeted else {})}


def test_overrides_merge_defaults_then_task_then_method():
    s = parse_suite(GOOD, "good.toml")
    runs = {r.run_id: r for r in s.runs()}
    assert len(runs) == 2 * 3 * 2
    a = runs["A-v1__ppo__s0"].config
    assert a == {"num_envs": 2, "method_kwargs": {"beta": 0.5, "ridge": 0.1}, "task": "A-v1", "method": "ppo",
                 "seed": 0, "total_steps": 500}
    b = runs["B-v1__cvm-b__s1"]
    assert b.label == "CVM b" and b.entry == "cvm-b"
    assert b.config["method"] == "cvm" and b.config["num_envs"] == 3 and b.config["seed"] == 1
    assert b.config["method_kwargs"] == {"beta": 0.9, "ridge": 0.1}  # merged key by key
    assert b.config["env_kwargs"] == {"max_episode_steps": 20}
    assert "label" not in b.config
    # seed-major order: the first len(tasks)*len(methods) runs are seed 0
    assert {r.seed for r in s.runs()[:6]} == {0}
    assert runs["A-v1__ppo__s0"].config_hash != runs["A-v1__ppo__s1"].config_hash


@pytest.mark.parametrize("text, needles", [
    (GOOD.replace('steps = 500', 'steps = 500\ntaks = ["x"]'), ["'taks'", "valid keys"]),
    (GOOD.replace('steps = 500', 'steps = "many"'), ["'steps'", "'many'"]),
    (GOOD.replace('seeds = [0, 1]', 'seeds = [0, 0]'), ["'seeds'", "duplicates"]),
    (GOOD.replace('seeds = [0, 1]', 'seeds = []'), ["'seeds'", "non-empty"]),
    (GOOD.replace('name = "t"\n', ''), ["missing", "'name'"]),
    (GOOD.replace('num_envs = 2', 'num_envz = 2'), ["[defaults]", "'num_envz'", "num_envs"]),
    (GOOD.replace('num_envs = 2', 'seed = 3'), ["[defaults]", "'seed'", "set by the suite"]),
    (GOOD.replace('[task_overrides."B-v1"]', '[task_overrides."C-v1"]'), ["C-v1", "not in 'tasks'"]),
    (GOOD.replace('[method_overrides."cvm-b"]', '[method_overrides."rnd"]'), ["'rnd'", "not in 'methods'"]),
    (GOOD.replace('label = "CVM b"', 'label = "cvm"'), ["share the label", "cvm"]),
    (GOOD.replace('method_kwargs = { beta = 0.9 }', 'method_kwargs = 3'), ["'method_kwargs'", "table"]),
    ("name = [", ["not valid TOML"]),
])
def test_malformed_suites_name_the_file_and_the_problem(text, needles):
    with pytest.raises(SuiteError) as e:
        parse_suite(text, "my-suite.toml")
    msg = str(e.value)
    assert "my-suite.toml" in msg
    for n in needles:
        assert n in msg, msg


def test_unknown_suite_lists_the_builtins():
    with pytest.raises(SuiteError, match="quick"):
        load_suite("no-such-suite")


def test_run_command_reports_a_malformed_suite_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("steps = 500", "steps = -1"))
    assert main(["run", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "'steps'" in err and "-1" in err
    assert not (tmp_path / "out").exists()


def test_builtin_suites_name_only_registered_tasks_and_methods():
    for name in builtin_suites():
        # every run's TrainConfig, and its kwargs against the real method classes and task constructors
        load_suite(name).validate()
    with pytest.raises(SuiteError, match="unknown task 'A-v1'"):
        parse_suite(GOOD, "x.toml").check_registries()
    typo = parse_suite(GOOD.replace('tasks = ["A-v1", "B-v1"]', 'tasks = ["PushCube-v1"]')
                       .replace('[task_overrides."B-v1"]', '[task_overrides."PushCube-v1"]')
                       .replace('"ppo", "cvm"', '"ppo", "cvn"'), "x.toml")
    with pytest.raises(SuiteError, match="'cvn'.*Did you mean 'cvm'"):
        typo.check_registries()


def test_dry_run_lists_every_run_and_trains_nothing(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('name = "d"\ntasks = ["PushCube-v1"]\nmethods = ["ppo", "rnd"]\nseeds = [3, 4]\nsteps = 10\n')
    assert main(["run", str(f), "--out", str(tmp_path / "out"), "--dry-run"]) == 0
    out, err = capsys.readouterr()
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["runs"] == 4 and summary["skipped"] == 0
    assert summary["pending"] == ["PushCube-v1__ppo__s3", "PushCube-v1__rnd__s3", "PushCube-v1__ppo__s4",
                                  "PushCube-v1__rnd__s4"]
    assert err.count("pending") == 4 and not (tmp_path / "out").exists()


def test_dry_run_of_a_gpu_suite_validates_and_lists_on_any_machine(tmp_path, capsys):
    assert main(["run", "generalization", "--out", str(tmp_path / "g"), "--dry-run"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"] == 240
    assert not (tmp_path / "g").exists()


def test_gpu_sized_suite_is_refused_on_a_cpu_machine(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():  # the check only applies without a GPU; assert it is skipped there
        from cvm_bench.suites.runner import check_cpu_sized

        check_cpu_sized(load_suite("paper"), gpus=1)
        return
    assert main(["run", "paper", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "512 envs per run" in err and "no CUDA GPU" in err and "--force" in err
    assert not (tmp_path / "p").exists()


def test_paper_suites_fix_one_layout_per_tier_and_joint_position_control():
    for name in ("paper", "ablations", "unsupervised"):
        for run in load_suite(name).runs():
            kw = run.config.get("env_kwargs", {})
            if "RoomCoverage" in run.task:
                assert isinstance(kw.get("layout_seed"), int) and "layout_pool" not in kw, (name, run.run_id)
            else:
                assert kw.get("control_mode") == "pd_joint_pos", (name, run.run_id)


def test_offline_paper_suite_senses_as_the_paper():
    """`offline`: egocentric sensing everywhere; manipulation on rgb + the joint-position proprio vector."""
    for run in load_suite("offline").runs():
        cfg = TrainConfig.from_dict(run.config)
        if "RoomCoverage" in run.task:
            assert cfg.obs_mode == "depth", run.run_id
        else:
            assert cfg.obs_mode == "rgb" and cfg.env_kwargs == {"control_mode": "pd_joint_pos", "proprio": "qpos"}


def test_generalization_suite_evaluates_on_held_out_layouts():
    s = load_suite("generalization")
    assert set(s.tasks) == {"CVM-RoomCoverage-Easy-v1", "CVM-RoomCoverage-Medium-v1", "CVM-RoomCoverage-Hard-v1"}
    assert set(s.methods) == set(load_suite("paper").methods) - {"ppo"}  # the paper's 8 methods
    for run in s.runs():
        train_pool = run.config["env_kwargs"]["layout_pool"]
        eval_pool = run.config["eval_env_kwargs"]["layout_pool"]
        assert len(train_pool) > 1 and eval_pool and not set(train_pool) & set(eval_pool)
