"""Results bundles (`cvm-bench export`), read by the leaderboard like the folder, merged, and the shipped
reference results a user's runs are placed against (`--reference`)."""

from __future__ import annotations

import json

import pytest

from cvm_bench.commands import main
from cvm_bench.suites import bundle, leaderboard, results

EASY, GRASP = "CVM-RoomCoverage-Easy-v1", "CVM-Grasp-v1"


def _md(*paths, reference=None):
    groups, _, _ = __import__("cvm_bench.commands.leaderboard", fromlist=["load_groups"]).load_groups(
        [str(p) for p in paths], reference=reference)
    return leaderboard.render_md(leaderboard.build_tables(groups))


def test_export_round_trips_and_the_leaderboard_reads_it_like_the_folder(tmp_path, make_run, capsys):
    runs = tmp_path / "runs"
    for seed, (s, c) in enumerate([(0.5, 0.4), (0.7, 0.6), (0.9, 0.5)]):
        make_run(runs, EASY, "cvm", seed, s, coverage=c, suite="quick", label="cvm", cpu_s=2.0)
        make_run(runs, EASY, "ppo", seed, s / 2, coverage=c / 2, suite="quick", label="ppo", cpu_s=2.0)
    (runs / "broken").mkdir()
    (runs / "broken" / "config.json").write_text("{not json")
    out = tmp_path / "results.json"
    assert main(["export", str(runs), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["format"] == "cvm-bench-results" and len(data["runs"]) == 6 and len(data["errors"]) == 1
    assert "left out a corrupt run record" in capsys.readouterr().err
    assert _md(out) == _md(runs)  # the same tables, from one file
    loaded = results.load_runs(out)
    rec = next(r for r in loaded.finished if r.method == "cvm" and r.seed == 1)
    assert rec.curves()["train/success_once"][-1] == pytest.approx(0.7) and rec.steps_per_cpu_s() == 500.0
    # to stdout, and merged with another folder: the seeds of both pool
    more = tmp_path / "more"
    make_run(more, EASY, "cvm", 3, 0.1, coverage=0.1, suite="quick", label="cvm")
    capsys.readouterr()
    assert main(["export", str(more)]) == 0
    (tmp_path / "more.json").write_text(capsys.readouterr().out)
    groups, _, _ = __import__("cvm_bench.commands.leaderboard", fromlist=["x"]).load_groups(
        [str(out), str(tmp_path / "more.json")])
    assert [len(g.runs) for g in groups if g.label == "cvm"] == [4]
    assert main(["leaderboard", str(out), str(tmp_path / "more.json")]) == 0
    assert "| cvm |" in capsys.readouterr().out
    # the report reads a bundle too (no coverage maps: a bundle holds no episode records)
    assert main(["report", str(out)]) == 0
    assert (tmp_path / "results-report" / "index.html").is_file()


def test_bad_bundles_are_named(tmp_path, make_run, capsys):
    runs = tmp_path / "runs"
    make_run(runs, EASY, "cvm", 0, 0.5, coverage=0.5)
    good = bundle.export(runs)
    cases = {"garbage.json": "{oops", "other.json": json.dumps({"format": "something-else"}),
             "future.json": json.dumps({**good, "version": 99})}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        assert main(["leaderboard", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert "not valid JSON" in err and "not a cvm-bench results bundle" in err and "version 99" in err
    bad = json.loads(json.dumps(good))
    bad["runs"][0]["final"]["success_rate"] = 7.0
    bad["runs"].append(json.loads(json.dumps(good["runs"][0])))
    bad["runs"][1]["config"]["seed"] = 1
    bad["runs"][1]["final"]["seed"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    loaded = results.load_runs(tmp_path / "bad.json")
    assert len(loaded.finished) == 1 and len(loaded.errors) == 1
    assert "runs[0]" in str(loaded.errors[0]) and "success_rate" in str(loaded.errors[0])


def test_a_gzip_bundle_reads_like_the_json_one_and_a_broken_one_is_named(tmp_path, make_run, capsys):
    import gzip

    runs = tmp_path / "runs"
    for seed in range(3):
        make_run(runs, EASY, "cvm", seed, 0.2 * seed, coverage=0.3 + 0.1 * seed)
    assert main(["export", str(runs), "--out", str(tmp_path / "r.json")]) == 0
    assert main(["export", str(runs), "--out", str(tmp_path / "r.json.gz")]) == 0
    packed = (tmp_path / "r.json.gz").read_bytes()
    assert gzip.decompress(packed) == (tmp_path / "r.json").read_bytes()  # the same bundle, compressed
    assert main(["export", str(runs), "--out", str(tmp_path / "again.json.gz")]) == 0
    assert (tmp_path / "again.json.gz").read_bytes() == packed  # no timestamp inside: the same runs, the same bytes
    assert _md(tmp_path / "r.json.gz") == _md(tmp_path / "r.json")
    (tmp_path / "cut.json.gz").write_bytes(packed[: len(packed) // 2])
    (tmp_path / "bad.json.gz").write_bytes(packed[:2] + b"not deflate at all")
    (tmp_path / "text.json.gz").write_bytes(gzip.compress(b"{oops"))
    capsys.readouterr()
    for name in ("cut.json.gz", "bad.json.gz", "text.json.gz"):
        assert main(["leaderboard", str(tmp_path / name)]) == 2
        err = capsys.readouterr().err
        assert name in err and ("corrupt" in err if name != "text.json.gz" else "not valid JSON" in err), err


def test_runs_are_placed_against_a_reference_and_refused_when_configured_otherwise(tmp_path, make_run,
                                                                                    monkeypatch, capsys):
    ref_runs = tmp_path / "ref"
    for seed in range(3):
        make_run(ref_runs, EASY, "cvm", seed, 0.6, coverage=0.5, suite="quick", label="cvm")
        make_run(ref_runs, EASY, "ppo", seed, 0.2, coverage=0.3, suite="quick", label="ppo")
    shipped = tmp_path / "reference"
    shipped.mkdir()
    (shipped / "quick.json").write_text(json.dumps(bundle.export(ref_runs)))
    monkeypatch.setattr(bundle, "reference_names", lambda: ["quick"])
    monkeypatch.setattr(bundle, "load_reference", lambda name: bundle.load_bundle(shipped / f"{name}.json"))
    mine = tmp_path / "mine"
    for seed in range(3):  # a new method, configured as the reference in everything else
        make_run(mine, EASY, "mynew", seed, 0.9, coverage=0.8, method_kwargs={"alpha": 1})
    md = _md(mine, reference="quick")
    assert "suite 'quick'" in md and "| mynew (yours) |" in md and "| cvm |" in md and "| ppo |" in md
    assert md.index("mynew (yours)") < md.index("| cvm |")  # ranked first
    other = tmp_path / "other"
    make_run(other, EASY, "mynew", 0, 0.9, coverage=0.8, total_steps=2000)
    with pytest.raises(bundle.ReferenceError, match="config field 'total_steps' is 2000, the reference's 1000"):
        _md(other, reference="quick")
    assert main(["leaderboard", str(other), "--reference", "quick"]) == 2
    assert "only the method may differ" in capsys.readouterr().err
    wrong = tmp_path / "wrong"
    make_run(wrong, GRASP, "mynew", 0, 0.9)
    with pytest.raises(bundle.ReferenceError, match="task 'CVM-Grasp-v1' is not in the reference"):
        _md(wrong, reference="quick")
    monkeypatch.undo()
    with pytest.raises(ValueError, match="unknown reference 'nope'"):
        bundle.load_reference("nope")


@pytest.mark.parametrize("name", ["quick", "offline-quick", "paper-cpu"])
def test_the_shipped_references_are_their_suites_as_defined_now(name):
    """cvm_bench/suites/reference/NAME.json holds one finished run of every run of suite NAME, each with the
    config hash the suite gives it today (a changed suite must be measured again and re-exported)."""
    from cvm_bench.suites.suite import load_suite

    assert set(bundle.reference_names()) == {"quick", "offline-quick", "paper-cpu"}
    ref = bundle.load_reference(name)
    assert not ref.errors and len(ref.finished) == len(ref.records)
    got = {(r.task, r.bench["entry"], r.seed): r.final["config_hash"] for r in ref.finished}  # (labels may differ)
    want = {(s.task, s.entry, s.seed): s.config_hash for s in load_suite(name).runs()}
    assert got == want
    assert {r.suite for r in ref.finished} == {name}
    tables = leaderboard.build_tables(results.pool(ref.finished))
    assert {t.key for t in tables} >= {f"success-{name}-sup", f"aggregate-success-{name}-sup"}


def test_export_and_leaderboard_of_a_bundle_as_subprocesses(tmp_path, make_run):
    import subprocess
    import sys

    for seed in (0, 1, 2):
        make_run(tmp_path / "runs", EASY, "cvm", seed, 0.5, coverage=0.4)
    out = subprocess.run([sys.executable, "-m", "cvm_bench", "export", str(tmp_path / "runs")], capture_output=True,
                         text=True, check=True).stdout
    assert json.loads(out)["format"] == "cvm-bench-results"
    (tmp_path / "r.json").write_text(out)
    table = subprocess.run([sys.executable, "-m", "cvm_bench", "leaderboard", str(tmp_path / "r.json")],
                           capture_output=True, text=True, check=True).stdout
    assert "| 1 | cvm |" in table and "IQM" in table
    bad = subprocess.run([sys.executable, "-m", "cvm_bench", "export", str(tmp_path / "r.json")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "is not a results folder" in bad.stderr
