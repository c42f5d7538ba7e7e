"""The command line: one module per verb, a fast --help, every bad input and OSError a one-line error.

Bad input is checked in this process (``main(argv)``); a child process only where the check needs one
(a fresh interpreter's imports, a file-size limit) and for the one real run of ``collect``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cvm_bench import commands
from cvm_bench.commands import main

VERBS = ("doctor", "solve", "collect", "train", "run", "leaderboard", "export", "normalize", "report", "coverage-map", "throughput")


def test_every_verb_is_one_explicit_module():
    parser = commands.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert set(VERBS) == set(sub.choices) and len(sub.choices) == len(commands.COMMANDS)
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
    base = ('name = "fs"\ntasks = ["CVM-RoomCoverage-Easy-v1"]\nmethods = ["ppo"]\nseeds = [0]\nsteps = 64\n'
            '[defaults]\nsim_backend = "torch"\nnum_envs = 2\nnum_steps = 16\neval_episodes = 0\ntensorboard = false\n')
    f, out = tmp_path / "fs.toml", tmp_path / "out"
    f.write_text(base + 'env_kwargs = { control_mode = "no_such_mode" }\n')  # valid name, fails in the env
    assert main(["run", str(f), "--out", str(out), "--no-progress", "--max-parallel", "1"]) == 1
    run_dir = out / "CVM-RoomCoverage-Easy-v1__ppo__s0"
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
        "export": ["export", str(results_dir), "--out", str(blocker / "r.json")],
        "report": ["report", str(results_dir), "--out", str(blocker)],
        "train": ["train", "--task", "PushCube-v1", "--steps", "64", "--out", str(blocker)],
        "throughput": ["throughput", "--task", "PushCube-v1", "--methods", "ppo", "--steps", "1",
                       "--out", str(blocker / "d")],
        "normalize": ["normalize", "quick", "--episodes", "1", "--out", str(blocker / "n.json")],
    }
    for name, argv in cases.items():
        assert main(argv) in (1, 2), name
        lines = capsys.readouterr().err.strip().splitlines()
        assert lines and lines[-1].startswith(f"cvm-bench {argv[0]}: error: ") and str(blocker) in lines[-1], \
            (name, lines)


FULL_DISK = """
import json, resource, signal, sys
from contextlib import redirect_stderr
from io import StringIO
from cvm_bench.commands import main
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a full disk, as the process sees it: every write past 100 bytes fails
resource.setrlimit(resource.RLIMIT_FSIZE, (100, 100))
out = []
for argv in json.loads(sys.argv[1]):
    with redirect_stderr(StringIO()) as err:
        out.append([main(argv), err.getvalue()])
print(json.dumps(out))
"""


def test_full_disk_is_one_line_and_leaves_no_temp_file(tmp_path, results_dir):
    cases = [(["leaderboard", str(results_dir), "--format", "html", "--out", str(tmp_path / "t.html")], tmp_path),
             (["report", str(results_dir), "--out", str(tmp_path / "rep")], tmp_path / "rep")]
    # one child for both commands: the file-size limit must not reach this process
    proc = subprocess.run([sys.executable, "-c", FULL_DISK, json.dumps([argv for argv, _ in cases])],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for (argv, where), (rc, err) in zip(cases, json.loads(proc.stdout.strip().splitlines()[-1])):
        assert rc == 1, (argv[0], err[-2000:])
        lines = err.strip().splitlines()
        assert "Traceback" not in err and lines[-1].startswith(f"cvm-bench {argv[0]}: error: File too large"), lines
        assert not [p for p in where.rglob("*") if p.name.endswith(".tmp")]


def test_unreadable_path_is_one_line(capsys):
    assert main(["coverage-map", "/proc/self/no/such/run"]) != 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("cvm-bench coverage-map: error: ") and "/proc/self/no/such/run" in err


def test_throughput_refuses_zero_envs(capsys):
    with pytest.raises(SystemExit) as e:
        main(["throughput", "--task", "PushCube-v1", "--methods", "ppo", "--num-envs", "0"])
    assert e.value.code == 2 and "--num-envs: must be an integer >= 1, got 0" in capsys.readouterr().err
    from cvm_bench.suites.throughput import measure

    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        measure("PushCube-v1", ["ppo"], 10, num_envs=0)


# --- collect: bad input in this process, one real (tiny) run in a child --------------------------------
@pytest.mark.parametrize("args, message", [
    (["CVM-Grasp-v1", "--env-kwargs", "{max_episode_steps: 3}"], "--env-kwargs: malformed JSON"),
    (["CVM-Grasp-v1", "--env-kwargs", "[3]"], "--env-kwargs must be a JSON object, got '[3]'"),
    (["CVM-Grasp-v1", "--episodes", "0"], "episodes must be an int >= 1, got 0"),
    (["PushCube-v1", "--episodes", "1"], "no solver for task 'PushCube-v1'"),
    (["CVM-Grasp-v1", "--env-kwargs", '{"bogus_key": 1}'], "collect env_kwargs: CVM-Grasp-v1 takes no argument "
                                                            "'bogus_key'; valid: "),
    (["CVM-Grasp-v1", "--env-kwargs", '{"max_episode_steps": "ten"}'], "collect env_kwargs['max_episode_steps']"),
    (["CVM-RoomCoverage-Easy-v1", "--sim-backend", "torch", "--env-kwargs", '{"camera_size": 64}'],
     "collect env_kwargs: CVM-RoomCoverage-Easy-v1 takes no argument 'camera_size'"),
])
def test_collect_bad_input_is_one_line(tmp_path, capsys, args, message):
    assert main(["collect", *args, "--out", str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "ds").exists()


def test_collect_subprocess_smoke(tmp_path):
    """``python -m cvm_bench collect`` as a user runs it: one short solver episode, the dataset and its card."""
    out = tmp_path / "ds"
    proc = subprocess.run(
        [sys.executable, "-m", "cvm_bench", "collect", "CVM-RoomCoverage-Easy-v1", "--episodes", "1", "--seed", "4",
         "--env-kwargs", '{"max_episode_steps": 12, "layout_seed": 0}', "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "CVM_BENCH_CACHE": str(tmp_path / "cache")})
    assert proc.returncode == 0, proc.stderr[-3000:]
    card = json.loads(proc.stdout)  # --json: one JSON object alone on stdout
    assert card == json.loads((out / "card.json").read_text())
    assert card["task"] == "CVM-RoomCoverage-Easy-v1" and card["episodes"] == 1 and card["seeds"] == [4, 4]  # first, last
    assert card["transitions"] == 12 and card["size_mb"] > 0  # the solver does not finish in 12 steps
    assert f"dataset: {out}" in proc.stderr
    meta = json.loads((out / "trajectories.json").read_text())
    assert meta["env_info"]["env_id"] == "CVM-RoomCoverage-Easy-v1" and meta["episodes"][0]["episode_seed"] == 4
    assert (out / "trajectories.h5").stat().st_size > 0
