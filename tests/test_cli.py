"""The command line: one module per verb, a fast --help, every bad input and OSError a one-line error."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from cvm_bench import commands
from cvm_bench.commands import main

VERBS = ("doctor", "solve", "train", "run", "leaderboard", "report", "coverage-map", "throughput")


def test_every_verb_is_one_explicit_module():
    parser = commands.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(VERBS) <= set(sub.choices) and len(sub.choices) == len(commands.COMMANDS)
    for module in commands.COMMANDS:
        assert callable(module.add_parser) and callable(module.run)


def test_help_imports_no_simulator_or_torch():
    probe = ("import sys, json\nfrom cvm_bench.commands import build_parser\nbuild_parser()\n"
             "print(json.dumps([m for m in ('torch', 'sapien', 'mani_skill') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
    out = subprocess.run([sys.executable, "-m", "cvm_bench", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and all(v in out.stdout for v in VERBS)


# --- suite files: every value validated when the suite loads (and by --dry-run) ---------------------
SUITE_HEAD = 'name = "bad"\ntasks = ["CVM-RoomCoverage-Easy-v1", "PushCube-v1"]\nmethods = ["ppo", "cvm", "cvm-k2"]\n' \
             'seeds = [0]\nsteps = 64\n[method_overrides."cvm-k2"]\nmethod = "cvm"\nmethod_kwargs = { K = 2 }\n'


@pytest.mark.parametrize("table, where, what", [
    ('[defaults]\nnum_envs = "two"', "[defaults] num_envs", "'two'"),
    ("[defaults]\nnum_envs = -1", "[defaults] num_envs", "-1"),
    ('[defaults]\nlearning_rate = "fast"', "[defaults] learning_rate", "'fast'"),
    ("[defaults]\nreward_free = 1", "[defaults] reward_free", "bool"),
    ("[defaults]\nenv_kwargs = { layout_sed = 0 }", "[defaults] env_kwargs.layout_sed", "layout_seed"),
    ('[task_overrides."CVM-RoomCoverage-Easy-v1"]\nenv_kwargs = { layout_seed = "zero" }',
     '[task_overrides."CVM-RoomCoverage-Easy-v1"] env_kwargs.layout_seed', "'zero'"),
    ('[task_overrides."PushCube-v1"]\neval_env_kwargs = { nope = 1 }',
     '[task_overrides."PushCube-v1"] eval_env_kwargs.nope', "takes no argument"),
    ('[method_overrides.cvm]\nmethod_kwargs = { betta = 0.1 }', '[method_overrides."cvm"] method_kwargs.betta',
     "valid: K"),
    ('[method_overrides.cvm]\nmethod_kwargs = { K = "four" }', '[method_overrides."cvm"] method_kwargs.K', "int"),
    ('[method_overrides.cvm]\nmethod_kwargs = { K = 2.5 }', '[method_overrides."cvm"] method_kwargs.K', "2.5"),
])
def test_suite_values_are_validated_at_load_naming_file_and_key(tmp_path, capsys, table, where, what):
    f = tmp_path / "bad.toml"
    # a variant's own table stays valid, so the bad value is the only problem
    text = SUITE_HEAD + table + "\n" if not table.startswith('[method_overrides."cvm-k2"]') else SUITE_HEAD
    f.write_text(text)
    for extra in (["--dry-run"], []):
        assert main(["run", str(f), "--out", str(tmp_path / "out"), "--no-progress", *extra]) == 2
        err = capsys.readouterr().err
        assert str(f) in err and where in err and what in err, err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()  # nothing written: nothing blocks the corrected suite


def test_failed_start_leaves_nothing_that_blocks_the_corrected_suite(tmp_path, capsys):
    base = ('name = "fs"\ntasks = ["PushCube-v1"]\nmethods = ["ppo"]\nseeds = [0]\nsteps = 64\n[defaults]\n'
            'num_envs = 1\nnum_steps = 16\neval_episodes = 0\ntensorboard = false\n')
    f, out = tmp_path / "fs.toml", tmp_path / "out"
    f.write_text(base + 'env_kwargs = { control_mode = "no_such_mode" }\n')  # valid name, fails in the env
    assert main(["run", str(f), "--out", str(out), "--no-progress", "--max-parallel", "1"]) == 1
    run_dir = out / "PushCube-v1__ppo__s0"
    assert (run_dir / "bench.json").exists() and not (run_dir / "final.json").exists()
    capsys.readouterr()
    f.write_text(base)  # corrected
    assert main(["run", str(f), "--out", str(out), "--no-progress", "--max-parallel", "1"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["done"] == 1 and not summary["failed"]
    assert "control_mode" not in json.loads((run_dir / "bench.json").read_text())["config"].get("env_kwargs", {})


# --- TrainConfig and --set ------------------------------------------------------------------------
def test_every_trainconfig_field_is_type_checked_naming_the_key():
    import dataclasses

    from cvm_bench.agents.config import TrainConfig

    for f in dataclasses.fields(TrainConfig):
        bad = {"wrong": "type"} if "dict" not in str(f.type) else ["not", "a", "dict"]
        with pytest.raises(ValueError, match=rf"TrainConfig\.{f.name}\b"):
            TrainConfig.from_dict({f.name: bad})


@pytest.mark.parametrize("setting, expect", [
    ("num_envs=two", "TrainConfig.num_envs must be int, got 'two'"),
    ("learning_rate=fast", "TrainConfig.learning_rate must be float, got 'fast'"),
    ("env_kwargs={\"reward_mode\": dense}", "--set env_kwargs: malformed JSON"),
    ("env_kwargs=reward_mode", "--set env_kwargs: malformed JSON"),
    ("method_kwargs=[1, 2", "--set method_kwargs: malformed JSON"),
    ("no_such_key=1", "--set no_such_key: unknown TrainConfig key"),
    ("num_envs", "--set expects KEY=VALUE"),
    ('method_kwargs={"K": "two"}', "TrainConfig.method_kwargs['K'] of 'cvm' must be int"),
])
def test_train_set_errors_name_the_key(tmp_path, capsys, setting, expect):
    argv = ["train", "--task", "PushCube-v1", "--method", "cvm", "--steps", "64", "--out", str(tmp_path / "r"),
            "--set", setting]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert expect in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r").exists()


# --- every OSError: one line, non-zero exit, in every command --------------------------------------
def _cli(*args, env=None, preexec_fn=None):
    return subprocess.run([sys.executable, "-m", "cvm_bench", *args], capture_output=True, text=True, timeout=300,
                          env=env, preexec_fn=preexec_fn)


@pytest.fixture
def results_dir(tmp_path):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("suites_fixtures", Path(__file__).parent / "suites" / "conftest.py")
    fixtures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fixtures)  # the suites' fixture run folders
    write_run = fixtures.write_run
    root = tmp_path / "res"
    for seed in (0, 1):
        write_run(root, "PushCube-v1", "ppo", seed, 0.5)
    return root


def test_out_that_is_a_file_is_one_line_in_every_command(tmp_path, results_dir, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cases = {
        "run": ["run", "quick", "--out", str(blocker), "--no-progress"],
        "leaderboard": ["leaderboard", str(results_dir), "--out", str(blocker / "t.md")],
        "report": ["report", str(results_dir), "--out", str(blocker)],
        "train": ["train", "--task", "PushCube-v1", "--steps", "64", "--out", str(blocker)],
        "throughput": ["throughput", "--task", "PushCube-v1", "--methods", "ppo", "--steps", "1",
                       "--out", str(blocker / "d")],
    }
    for name, argv in cases.items():
        assert main(argv) in (1, 2), name
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines and lines[-1].startswith(f"cvm-bench {argv[0]}: error: ") and str(blocker) in lines[-1], \
            (name, lines)


def test_full_disk_is_one_line_and_leaves_no_temp_file(tmp_path, results_dir):
    import resource
    import signal

    def small_files():  # a full disk, as the process sees it: every write past 100 bytes fails
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (100, 100))

    for argv, where in ((["leaderboard", str(results_dir), "--format", "html", "--out", str(tmp_path / "t.html")],
                         tmp_path), (["report", str(results_dir), "--out", str(tmp_path / "rep")], tmp_path / "rep")):
        out = _cli(*argv, preexec_fn=small_files)
        assert out.returncode == 1, out.stderr[-2000:]
        lines = out.stderr.strip().splitlines()
        assert "Traceback" not in out.stderr and lines[-1].startswith(f"cvm-bench {argv[0]}: error: File too large")
        assert not [p for p in where.rglob("*") if p.name.endswith(".tmp")]


def test_unreadable_path_is_one_line(tmp_path):
    out = _cli("coverage-map", "/proc/self/no/such/run")
    assert out.returncode != 0 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("cvm-bench coverage-map: error: ")


def test_throughput_refuses_zero_envs(capsys):
    with pytest.raises(SystemExit) as e:
        main(["throughput", "--task", "PushCube-v1", "--methods", "ppo", "--num-envs", "0"])
    assert e.value.code == 2 and "--num-envs: must be an integer >= 1, got 0" in capsys.readouterr().err
    from cvm_bench.suites.throughput import measure

    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        measure("PushCube-v1", ["ppo"], 10, num_envs=0)
