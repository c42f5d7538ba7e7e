"""Normalised scores (cvm_bench/suites/normalize.py): the reference points' maths and matching, a real measurement
on the torch simulator, the leaderboard's normalised tables and aggregates, the CLI verb, and the shipped points."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from cvm_bench.commands import main
from cvm_bench.suites import bundle, leaderboard, normalize, results

EASY = "CVM-RoomCoverage-Easy-v1"


def _entry(task=EASY, env_kwargs=None, simulator="ManiSkill", success=(0.0, 0.5), coverage=(0.2, 0.8)):
    e = {"setting": {"task": task, "simulator": simulator, "env_kwargs": env_kwargs or {}},
         "success_once": {"random": success[0], "solver": success[1]}}
    if coverage is not None:
        e["coverage"] = {"random": coverage[0], "explorer": coverage[1]}
    return e


def test_normalised_score_maths_and_matching():
    e = _entry()
    assert normalize.normalized(0.8, "coverage", e) == pytest.approx(1.0)
    assert normalize.normalized(0.2, "coverage", e) == pytest.approx(0.0)
    assert normalize.normalized(0.5, "coverage", e) == pytest.approx(0.5)
    assert normalize.normalized(0.1, "coverage", e) == pytest.approx(-1 / 6)  # below random: negative
    assert normalize.normalized(0.25, "success_once", e) == pytest.approx(0.5)
    assert normalize.normalized(0.3, "success_once", _entry(success=(0.2, 0.2))) is None  # no spread: no score
    assert normalize.normalized(None, "coverage", e) is None and normalize.normalized(0.5, "coverage", None) is None
    cfg = {"task": EASY, "env_kwargs": {"layout_seed": 0}, "eval_env_kwargs": {"max_episode_steps": 9},
           "sim_backend": "torch"}
    assert normalize.setting_of(cfg) == {"task": EASY, "simulator": "torch",
                                         "env_kwargs": {"layout_seed": 0, "max_episode_steps": 9}}
    mine = _entry(env_kwargs={"max_episode_steps": 9, "layout_seed": 0}, simulator="torch")
    assert normalize.points_for(cfg, [e, mine]) is mine
    assert normalize.points_for({**cfg, "sim_backend": "cpu"}, [e, mine]) is None  # another simulator


def test_points_files_are_checked(tmp_path):
    with pytest.raises(ValueError, match="not a cvm-bench normalization file"):
        normalize.check_points_file({"entries": []}, "x.json")
    bad = {"format": normalize.FORMAT, "entries": [{"setting": {"task": EASY}, "coverage": {"random": 0.1}}]}
    with pytest.raises(ValueError, match=r"x.json: entries\[0\] must hold 'setting'"):
        normalize.check_points_file(bad, "x.json")
    p = tmp_path / "p.json"
    p.write_text("{oops")
    with pytest.raises(ValueError, match="p.json: not valid JSON"):
        normalize.load_points([p])


def test_measure_on_the_torch_simulator_explorer_beats_random():
    cfg = {"task": EASY, "method": "ppo", "seed": 0, "total_steps": 64, "sim_backend": "torch", "device": "cpu",
           "num_envs": 4, "obs_mode": "egocentric", "env_kwargs": {"layout_seed": 0, "max_episode_steps": 120}}
    e = normalize.measure(cfg, episodes=3)
    assert e["setting"] == {"task": EASY, "simulator": "torch", "env_kwargs": {"layout_seed": 0, "max_episode_steps": 120}}
    assert 0 < e["coverage"]["random"] < e["coverage"]["explorer"] <= 1
    assert e["success_once"]["random"] == 0.0 and e["episodes"] == 3


def test_leaderboard_normalises_with_points_and_says_so(tmp_path, make_run, capsys):
    for seed, (cvm, ppo) in enumerate(((0.6, 0.3), (0.7, 0.4), (0.65, 0.2))):
        make_run(tmp_path / "runs", EASY, "cvm", seed, 0.25, coverage=cvm)
        make_run(tmp_path / "runs", EASY, "ppo", seed, 0.0, coverage=ppo)
    points = tmp_path / "points.json"
    points.write_text(json.dumps({"format": normalize.FORMAT, "version": 1, "entries": [_entry()]}))
    # raw per-task tables; the aggregate is normalised (every task has points)
    assert main(["leaderboard", str(tmp_path / "runs"), "--points", str(points), "--format", "csv"]) == 0
    rows = list(__import__("csv").DictReader(__import__("io").StringIO(capsys.readouterr().out)))
    cov = {r["method"]: float(r["mean"]) for r in rows if r["table"].startswith("coverage-") and r["column"] == "Nav-easy"}
    assert cov["cvm"] == pytest.approx(65.0)  # raw %
    agg = {r["method"]: float(r["mean"]) for r in rows if r["table"].startswith("aggregate-coverage") and r["column"] == "Mean"}
    assert agg["cvm"] == pytest.approx(100 * (0.65 - 0.2) / 0.6) and agg["ppo"] == pytest.approx(100 * (0.3 - 0.2) / 0.6, abs=1e-3)
    # --normalized: the per-task tables too, titled
    assert main(["leaderboard", str(tmp_path / "runs"), "--points", str(points), "--normalized"]) == 0
    out = capsys.readouterr().out
    assert "(normalised: random policy = 0, scripted explorer = 100)" in out, out
    assert "**75.0% ± 4.8%**" in out, out  # (0.65 - 0.2) / (0.8 - 0.2)
    # without points for the setting: raw aggregates, and the caption says which setting lacks them
    assert main(["leaderboard", str(tmp_path / "runs")]) == 0
    out = capsys.readouterr().out
    assert "Raw scores: no normalisation reference points for CVM-RoomCoverage-Easy-v1 (ManiSkill" in out


def test_normalize_cli_smoke(tmp_path):
    suite = tmp_path / "tiny.toml"
    suite.write_text(f'''name = "tiny"
tasks = ["{EASY}"]
methods = ["ppo", "cvm"]
seeds = [0]
steps = 64
[defaults]
sim_backend = "torch"
device = "cpu"
num_envs = 2
obs_mode = "egocentric"
env_kwargs = {{ layout_seed = 0, max_episode_steps = 60 }}
''')
    out = tmp_path / "points.json"
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    r = subprocess.run([sys.executable, "-m", "cvm_bench", "normalize", str(suite), "--episodes", "2", "--out",
                        str(out), "--json"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)["entries"]
    assert len(printed) == 1 and printed[0]["command"] == f"cvm-bench normalize {suite} --episodes 2"  # one setting
    saved = normalize.load_points([out])
    assert normalize.points_for({"task": EASY, "sim_backend": "torch", "env_kwargs": {"layout_seed": 0,
                                                                                     "max_episode_steps": 60}}, saved)
    r = subprocess.run([sys.executable, "-m", "cvm_bench", "normalize", str(suite), "--episodes", "0"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "--episodes must be an int >= 1, got 0" in r.stderr


@pytest.mark.parametrize("name", bundle.reference_names())
def test_the_shipped_points_cover_every_shipped_reference(name):
    """Every task setting of the shipped reference results has shipped reference points (solver success spread
    for success, and coverage for navigation), so their aggregates are normalised."""
    entries = normalize.load_points()
    runs = bundle.load_reference(name).finished
    for r in runs:
        e = normalize.points_for(r.config, entries)
        assert e is not None, normalize.setting_of(r.config)
        assert normalize.normalized(0.5, "success_once", e) is not None, e
        if r.metric("coverage") is not None:
            assert e["coverage"]["random"] < e["coverage"]["explorer"], e
    tables = leaderboard.build_tables(results.pool(runs))
    aggs = [t for t in tables if t.key.startswith("aggregate-")]
    assert aggs and all("Scores normalised per task" in t.caption for t in aggs)
