"""Leaderboard arithmetic against hand-computed values, pooling refusals, corrupt records."""

from __future__ import annotations

import csv
import io
import json
import re

import pytest

from cvm_bench.commands import main
from cvm_bench.suites import leaderboard, results

EASY, GRASP = "CVM-RoomCoverage-Easy-v1", "CVM-Grasp-v1"


@pytest.fixture
def runs_dir(tmp_path, make_run):
    # cvm on Easy: success 0.5, 0.7, 0.9 -> mean 70.0 %, sample std 20.0 %
    # none on Easy: 0.1, 0.2, 0.3 -> mean 20.0 %, std 10.0 %
    # coverage cvm: 0.4, 0.6, 0.5 -> mean 50.0 %, std 10.0 %, sem 10/sqrt(3) = 5.77 %
    for seed, (s, c) in enumerate([(0.5, 0.4), (0.7, 0.6), (0.9, 0.5)]):
        make_run(tmp_path, EASY, "cvm", seed, s, coverage=c, sps=950.0)
    for seed, (s, c) in enumerate([(0.1, 0.2), (0.2, 0.2), (0.3, 0.2)]):
        make_run(tmp_path, EASY, "ppo", seed, s, coverage=c, sps=1000.0)
    # Grasp: cvm 0.8, 1.0 -> 90 % +- 14.1 %; none 1.0, 1.0 -> 100 % +- 0 %
    for seed, s in enumerate([0.8, 1.0]):
        make_run(tmp_path, GRASP, "cvm", seed, s)
    for seed, s in enumerate([1.0, 1.0]):
        make_run(tmp_path, GRASP, "ppo", seed, s)
    return tmp_path


def _tables(root):
    loaded = results.load_runs(root)
    assert not loaded.errors
    return leaderboard.build_tables(results.pool(loaded.finished))


def test_success_table_mean_std_rank_bold(runs_dir):
    tables = _tables(runs_dir)
    succ = next(t for t in tables if t.key.startswith("success"))
    assert succ.columns == ["Nav-easy", "Grasp", "Average"]
    rows = {r.method: r for r in succ.rows}
    easy_cvm = rows["cvm"].cells[0].stat
    assert easy_cvm.n == 3 and easy_cvm.mean == pytest.approx(70.0) and easy_cvm.std == pytest.approx(20.0)
    assert rows["ppo"].cells[0].stat.std == pytest.approx(10.0)
    assert rows["cvm"].cells[1].stat.std == pytest.approx(14.1421356)
    # averages: cvm (70 + 90) / 2 = 80, none (20 + 100) / 2 = 60 -> cvm ranks first
    assert rows["cvm"].cells[2].stat.mean == pytest.approx(80.0)
    assert [r.method for r in succ.rows] == ["cvm", "ppo"] and rows["cvm"].rank == 1 and rows["ppo"].rank == 2
    assert rows["cvm"].cells[0].bold and not rows["ppo"].cells[0].bold
    assert rows["ppo"].cells[1].bold and not rows["cvm"].cells[1].bold
    md = leaderboard.render_md(tables)
    assert "| 1 | cvm | ManiSkill | **70.0% ± 20.0%** | 90.0% ± 14.1% (n=2) | **80.0%** |" in md, md
    assert "| 2 | ppo | ManiSkill | 20.0% ± 10.0% | **100.0% ± 0.0% (n=2)** | 60.0% |" in md, md


def test_sim_column_says_which_simulator(tmp_path, make_run):
    for seed in (0, 1):
        make_run(tmp_path, EASY, "cvm", seed, 0.5, coverage=0.5, sim_backend="torch")
        make_run(tmp_path, EASY, "ppo", seed, 0.2, coverage=0.3, sim_backend="cpu")
    tables = _tables(tmp_path)
    succ = next(t for t in tables if t.key.startswith("success"))
    assert {r.method: r.sim for r in succ.rows} == {"cvm": "torch", "ppo": "ManiSkill CPU"}
    md = leaderboard.render_md([succ])
    assert "| Rank | Method | Sim | Nav-easy | Average |" in md and "| 1 | cvm | torch |" in md, md
    assert ",cvm,torch,Nav-easy," in leaderboard.render_csv([succ])
    assert '<td class="sim">torch</td>' in leaderboard.render_html_tables([succ])


def test_coverage_and_throughput_tables(runs_dir):
    tables = {t.key: t for t in _tables(runs_dir)}
    cov = next(t for k, t in tables.items() if k.startswith("coverage"))
    assert cov.columns == ["Nav-easy", "Mean over tiers"]
    c = {r.method: r for r in cov.rows}["cvm"].cells[0].stat
    assert c.mean == pytest.approx(50.0) and c.sem == pytest.approx(10.0 / 3 ** 0.5)
    tp = next(t for k, t in tables.items() if k.startswith("throughput-runs") and "Easy" in k)
    rows = {r.method: r for r in tp.rows}
    assert rows["ppo"].cells[1].stat.mean == pytest.approx(0.0)
    assert rows["cvm"].cells[1].stat.mean == pytest.approx(5.0)  # (1000 - 950) / 1000


def test_csv_is_tidy_and_exact(runs_dir, capsys):
    assert main(["leaderboard", str(runs_dir), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    cell = next(r for r in rows if r["table"].startswith("success") and r["method"] == "cvm"
                and r["column"] == "Nav-easy")
    assert float(cell["mean"]) == pytest.approx(70.0) and float(cell["std"]) == pytest.approx(20.0)
    assert cell["n"] == "3" and cell["rank"] == "1"


def test_html_has_a_row_per_method(runs_dir, capsys):
    assert main(["leaderboard", str(runs_dir), "--format", "html"]) == 0
    out = capsys.readouterr().out
    table = re.search(r'<table class="leaderboard" id="success[^"]*">(.*?)</table>', out, re.S).group(1)
    assert re.findall(r'<tr data-method="([^"]+)"', table) == ["cvm", "ppo"]


def test_refuses_to_pool_different_budgets(tmp_path, make_run):
    make_run(tmp_path, EASY, "cvm", 0, 0.5)
    odd = make_run(tmp_path, EASY, "cvm", 1, 0.5, total_steps=2000)
    with pytest.raises(results.PoolingError) as e:
        results.pool(results.load_runs(tmp_path).finished)
    assert "'total_steps'" in str(e.value) and str(odd) in str(e.value) and "2000" in str(e.value)


def test_refuses_to_compare_methods_under_different_task_configs(tmp_path, make_run, capsys):
    make_run(tmp_path, EASY, "cvm", 0, 0.5)
    make_run(tmp_path, EASY, "ppo", 0, 0.5, env_kwargs={"max_episode_steps": 10})
    assert main(["leaderboard", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "'env_kwargs'" in err and "max_episode_steps" in err and "refusing" in err


def test_method_settings_do_not_block_comparison_but_split_within_a_method(tmp_path, make_run):
    make_run(tmp_path, EASY, "cvm", 0, 0.5, int_coef=0.1)
    make_run(tmp_path, EASY, "ppo", 0, 0.5, int_coef=1.0)  # other methods may differ in method settings
    assert len(results.pool(results.load_runs(tmp_path).finished)) == 2
    make_run(tmp_path, EASY, "cvm", 1, 0.5, int_coef=0.2)
    with pytest.raises(results.PoolingError, match="'int_coef'"):
        results.pool(results.load_runs(tmp_path).finished)


def test_seeds_of_different_versions_are_marked_and_refused_with_strict(tmp_path, make_run, capsys):
    make_run(tmp_path, EASY, "cvm", 0, 0.5, versions={"torch": "x", "cvm_bench": "0.1.0"})
    odd = make_run(tmp_path, EASY, "cvm", 1, 0.7, versions={"torch": "x", "cvm_bench": "0.2.0"})
    make_run(tmp_path, EASY, "ppo", 0, 0.2, versions={"torch": "x", "cvm_bench": "0.1.0"})
    make_run(tmp_path, EASY, "ppo", 1, 0.2, versions={"torch": "x", "cvm_bench": "0.1.0"})
    groups = {g.label: g for g in results.pool(results.load_runs(tmp_path).finished)}
    assert groups["ppo"].mixed_versions is None
    assert groups["cvm"].mixed_versions.startswith("cvm_bench 0.1.0") and str(odd) in groups["cvm"].mixed_versions
    assert main(["leaderboard", str(tmp_path)]) == 0
    out = capsys.readouterr()
    assert "| cvm [mixed versions] |" in out.out and "| ppo |" in out.out
    assert "'cvm' on CVM-RoomCoverage-Easy-v1 were trained under different versions: cvm_bench 0.1.0" in out.err
    assert main(["leaderboard", str(tmp_path), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "refusing to pool runs of 'cvm'" in err and "0.2.0" in err and "--strict" in err


def test_corrupt_records_are_named_and_the_others_still_aggregate(runs_dir, capsys):
    bad_json = runs_dir / f"{EASY}__cvm__s2" / "final.json"
    bad_json.write_text('{"task": "CVM-Ro')
    wrong = runs_dir / f"{EASY}__ppo__s2" / "final.json"
    fin = json.loads(wrong.read_text())
    fin["success_rate"] = 7.0
    wrong.write_text(json.dumps(fin))
    loaded = results.load_runs(runs_dir)
    assert {e.path for e in loaded.errors} == {bad_json, wrong}
    assert main(["leaderboard", str(runs_dir)]) == 0
    out, err = capsys.readouterr()
    assert str(bad_json) in err and "not valid JSON" in err
    assert str(wrong) in err and "'success_rate'" in err and "7.0" in err
    # the remaining two seeds still aggregate: cvm 0.5, 0.7 -> 60.0 % +- 14.1 %
    assert "60.0% ± 14.1%" in out
    assert main(["leaderboard", str(runs_dir), "--strict"]) == 2


def test_unfinished_runs_are_left_out(tmp_path, make_run, capsys):
    make_run(tmp_path, EASY, "cvm", 0, 0.5)
    (make_run(tmp_path, EASY, "cvm", 1, 0.9) / "final.json").unlink()
    assert main(["leaderboard", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "1 unfinished" in err and "50.0%" in out and "(n=" not in out


def test_truncated_last_metrics_line_is_ignored(tmp_path, make_run):
    d = make_run(tmp_path, EASY, "cvm", 0, 0.5, curve_len=3)
    with open(d / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 3, "env_st')
    curves = results.load_run(d).curves()
    assert curves["iteration"] == [0.0, 1.0, 2.0]
    (d / "metrics.jsonl").write_text('{"a": 1}\nnot json\n{"a": 2}\n')
    with pytest.raises(results.RecordError, match="line 2"):
        results.load_run(d).curves()


def test_throughput_file_becomes_table_4(tmp_path, make_run, capsys):
    make_run(tmp_path, EASY, "cvm", 0, 0.5)
    (tmp_path / f"throughput_{EASY}.json").write_text(json.dumps({
        "task": EASY, "steps": 2000, "repeats": 3, "methods": {
            "ppo": {"steps_per_s": 400.0, "overhead_pct": 0.0, "steps_per_cpu_s": 200.0, "overhead_cpu_pct": 0.0},
            "cvm": {"steps_per_s": 380.0, "overhead_pct": 5.0, "steps_per_cpu_s": 190.0, "overhead_cpu_pct": 5.0},
        }}))
    assert main(["leaderboard", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "median of 3 round-robin repeats" in out
    assert "| ppo | 400 | 0.0% | 200 | 0.0% |" in out and "| cvm | 380 | 5.0% | 190 | 5.0% |" in out


def test_run_throughput_table_uses_cpu_seconds_when_recorded(tmp_path, make_run, capsys):
    # 1000 steps: none 100 and 100 CPU s -> 10 steps per CPU s; cvm 100 and 122.22 CPU s -> 10 and 8.18,
    # mean 9.09 -> CPU overhead 9.09 %
    for seed, c in enumerate([100.0, 100.0]):
        make_run(tmp_path, EASY, "ppo", seed, 0.5, sps=50.0, cpu_s=c)
    for seed, c in enumerate([100.0, 1000 / (8 + 2 / 11)]):
        make_run(tmp_path, EASY, "cvm", seed, 0.5, sps=60.0, cpu_s=c)
    tp = next(t for t in _tables(tmp_path) if t.key.startswith("throughput-runs"))
    assert tp.columns == ["steps/s", "Overhead vs ppo", "steps per CPU s", "CPU overhead"]
    rows = {r.method: r for r in tp.rows}
    assert rows["cvm"].cells[1].stat.mean == pytest.approx(-20.0)  # wall clock: 60 vs 50 steps/s
    assert rows["cvm"].cells[2].stat.mean == pytest.approx(10 - 10 / 11)
    assert rows["cvm"].cells[3].stat.mean == pytest.approx(100 / 11)


def test_a_field_missing_from_older_runs_is_named(tmp_path, make_run):
    make_run(tmp_path, EASY, "cvm", 0, 0.5)
    make_run(tmp_path, EASY, "cvm", 1, 0.5, new_field=32)
    with pytest.raises(results.PoolingError, match="'new_field' differs: .* has no such field .* has 32"):
        results.pool(results.load_runs(tmp_path).finished)


def test_intrinsic_diagnostics_read_from_new_and_old_final_keys(tmp_path, make_run):
    new = results.load_run(make_run(tmp_path, EASY, "cvm", 0, 0.5))
    old = results.load_run(make_run(tmp_path, EASY, "cvm", 1, 0.5, old_final_keys=True))
    for r in (new, old):
        assert r.final["intrinsic/logdet_growth"] == 3.0 and r.final["intrinsic/drift"] == 0.0
        assert "logdet_growth" not in r.final and "drift" not in r.final
    group = results.pool([new, old])[0]
    assert group.stat("intrinsic/logdet_growth").mean == 3.0 and group.stat("intrinsic/logdet_growth").n == 2
    bad = make_run(tmp_path, EASY, "cvm", 2, 0.5)
    fin = json.loads((bad / "final.json").read_text())
    fin["intrinsic/drift"] = "high"
    (bad / "final.json").write_text(json.dumps(fin))
    with pytest.raises(results.RecordError, match="'intrinsic/drift' must be a number"):
        results.load_run(bad)


def test_declared_metrics_become_tables_ranked_in_their_direction(tmp_path, make_run):
    # final.json as the trainer writes it now: the declarations plus eval/<name> for each
    declared = [{"name": "success_once", "aggregate": "any", "key": "success"},
                {"name": "collisions", "aggregate": "mean", "higher_is_better": False, "doc": "Collisions per step"},
                {"name": "hidden", "aggregate": "max", "table": False}]
    for method, value in (("cvm", 0.2), ("ppo", 0.1)):
        d = make_run(tmp_path, GRASP, method, 0, 0.5)
        final = json.loads((d / "final.json").read_text())
        final.update({"metrics": declared, "eval/success_once": 0.5, "eval/collisions": value, "eval/hidden": 1.0})
        (d / "final.json").write_text(json.dumps(final))
    tables = _tables(tmp_path)
    assert [t.key for t in tables if not t.key.startswith("throughput")] == [
        "success-runs-sup", "aggregate-success-runs-sup", "collisions-runs-sup"]
    coll = tables[2]
    assert coll.title == "Collisions per step" and "lower is better" in coll.caption
    assert [(r.method, r.rank, r.cells[0].stat.mean, r.cells[0].bold) for r in coll.rows] == [
        ("ppo", 1, 0.1, True), ("cvm", 2, 0.2, False)]
    # a declaration that is not one is named with its file
    bad = tmp_path / f"{GRASP}__ppo__s0" / "final.json"
    final = json.loads(bad.read_text())
    final["metrics"] = [{"name": "collisions", "aggregate": "median"}]
    bad.write_text(json.dumps(final))
    loaded = results.load_runs(tmp_path)
    assert [e.path for e in loaded.errors] == [bad] and "aggregate='median'" in str(loaded.errors[0])


def test_aggregate_table_iqm_intervals_probability_of_improvement_and_warning(tmp_path, make_run):
    """Hand-checked aggregates: IQM / mean / optimality gap of all runs pooled over tasks, stratified-bootstrap
    intervals that contain them, P(> ppo) from the per-task pairwise comparisons, ranking by IQM, bold by
    interval overlap, and a warning in the caption with fewer than 3 seeds."""
    from cvm_bench.suites import stats

    vals = {"cvm": {EASY: [0.5, 0.7, 0.9, 0.6], GRASP: [0.8, 1.0, 0.9, 0.7]},
            "rnd": {EASY: [0.4, 0.5, 0.6, 0.5], GRASP: [0.6, 0.7, 0.8, 0.9]},
            "ppo": {EASY: [0.1, 0.2, 0.3, 0.0], GRASP: [0.5, 0.4, 0.6, 0.3]}}
    for method, by_task in vals.items():
        for task, xs in by_task.items():
            for seed, x in enumerate(xs):
                make_run(tmp_path, task, method, seed, x)
    tables = _tables(tmp_path)
    agg = next(t for t in tables if t.key.startswith("aggregate-success"))
    assert agg.columns == ["IQM", "Mean", "Optimality gap", "P(> ppo)", "P(> best baseline)"]
    rows = {r.method: r for r in agg.rows}
    assert [r.method for r in agg.rows] == ["cvm", "rnd", "ppo"]  # by IQM
    cvm = sorted(vals["cvm"][EASY] + vals["cvm"][GRASP])  # 8 runs: the IQM is the mean of the middle 4
    iqm, gap = rows["cvm"].cells[0].interval, rows["cvm"].cells[2].interval
    assert iqm.value == pytest.approx(sum(cvm[2:6]) / 4) and iqm.low <= iqm.value <= iqm.high and iqm.runs == 8
    assert rows["cvm"].cells[1].interval.value == pytest.approx(sum(cvm) / 8)
    assert gap.value == pytest.approx(1 - sum(cvm) / 8)
    # P(cvm > ppo): every cvm run beats every ppo run on Easy (1.0); on Grasp 15.5 of 16 pairs... computed here
    g = sum((a > b) + 0.5 * (a == b) for a in vals["cvm"][GRASP] for b in vals["ppo"][GRASP]) / 16
    assert rows["cvm"].cells[3].interval.value == pytest.approx((1.0 + g) / 2)
    assert rows["ppo"].cells[3].interval.value == pytest.approx(0.5)  # itself
    assert "best baseline: rnd" in agg.caption and rows["rnd"].cells[4].interval.value == pytest.approx(0.5)
    # bold: the best IQM, and every other whose interval overlaps it; ppo's does not
    best = rows["cvm"].cells[0].interval
    assert rows["cvm"].cells[0].bold and rows["rnd"].cells[0].bold == rows["rnd"].cells[0].interval.overlaps(best)
    assert not rows["ppo"].cells[0].bold
    assert "WARNING" not in agg.caption and f"{stats.BOOTSTRAP_SAMPLES} bootstrap samples" in agg.caption
    md = leaderboard.render_md([agg])
    assert f"| 1 | cvm | ManiSkill | **{100 * iqm.value:.1f}% [{100 * iqm.low:.1f}, {100 * iqm.high:.1f}]** |" in md
    again = next(t for t in _tables(tmp_path) if t.key.startswith("aggregate-success"))
    assert [c.interval for c in again.rows[0].cells] == [c.interval for c in agg.rows[0].cells]  # seeded
    csv_rows = list(csv.DictReader(io.StringIO(leaderboard.render_csv([agg]))))
    first = next(r for r in csv_rows if r["method"] == "cvm" and r["column"] == "IQM")
    assert float(first["mean"]) == pytest.approx(100 * iqm.value) and float(first["ci_low"]) <= float(first["mean"])
    # two seeds: the table says its intervals mean little
    few = tmp_path / "few"
    for method in ("cvm", "ppo"):
        for seed in (0, 1):
            make_run(few, EASY, method, seed, 0.3 + 0.2 * seed + (0.3 if method == "cvm" else 0))
    agg2 = next(t for t in _tables(few) if t.key.startswith("aggregate-success"))
    assert agg2.caption.startswith("WARNING: 2 run(s) per task") and "fewer than 3" in agg2.caption
    make_run(few, EASY, "rnd", 0, 0.5)  # one method with one run: the warning and the range say so
    agg3 = next(t for t in _tables(few) if t.key.startswith("aggregate-success"))
    assert agg3.caption.startswith("WARNING: 1 run(s) per task") and "1-2 per task and method" in agg3.caption


def test_the_plain_learners_names_are_the_registrys():
    from cvm_bench.agents.intrinsic import registry

    assert {registry.canonical(m) for m in leaderboard.PLAIN_METHODS} == {registry.NO_BONUS}
    assert set(leaderboard.PLAIN_METHODS) == {n for n in registry.names(aliases=True)
                                              if registry.canonical(n) == registry.NO_BONUS}


def test_runs_on_privileged_observations_are_marked(tmp_path, make_run, capsys):
    make_run(tmp_path, EASY, "cvm", 0, 0.5, coverage=0.5, obs_mode="state")
    make_run(tmp_path, EASY, "ppo", 0, 0.2, coverage=0.3, obs_mode="egocentric")
    assert main(["leaderboard", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| cvm [privileged] |" in out and "| ppo |" in out
    assert main(["leaderboard", str(tmp_path), "--format", "csv"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {r["method"] for r in rows if r["marks"] == "privileged"} == {"cvm"}  # the method stays plain in CSV
    assert all(r["marks"] == "" for r in rows if r["method"] == "ppo")
