"""The HTML report in a real headless browser (Debian's chromium: the suite's one browser launch), and the
plots' arithmetic. The report of real runs, with coverage maps, is checked file by file in test_runner.py."""

from __future__ import annotations

import importlib.util
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from browser import check_report_files, check_report_in_browser

from cvm_bench.commands import main
from cvm_bench.suites.plots import aggregate_curves

EASY = "CVM-RoomCoverage-Easy-v1"


def test_aggregate_curves_by_hand():
    a = (np.array([0.0, 10.0]), np.array([0.0, 1.0]))
    b = (np.array([0.0, 5.0, 20.0]), np.array([1.0, 1.0, 3.0]))
    grid, mean, sem = aggregate_curves([a, b], points=3)
    assert grid.tolist() == [0.0, 5.0, 10.0]  # where both runs have data: up to the shorter run
    # run a: 0, 0.5, 1; run b: 1, 1, 5/3 -> means 0.5, 0.75, 4/3
    assert mean == pytest.approx([0.5, 0.75, 4 / 3])
    assert sem[0] == pytest.approx(np.std([0.0, 1.0], ddof=1) / np.sqrt(2))
    late = (np.array([4.0, 8.0]), np.array([2.0, 2.0]))
    grid, mean, _ = aggregate_curves([a, late], points=3)
    assert grid.tolist() == [4.0, 6.0, 8.0] and mean == pytest.approx([1.2, 1.3, 1.4])


@pytest.fixture(scope="module")
def report_index(tmp_path_factory):
    """The report of 3 methods x 2 seeds of fixture runs (written once for this module's tests)."""
    spec = importlib.util.spec_from_file_location("suites_fixtures", Path(__file__).with_name("conftest.py"))
    fixtures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fixtures)  # the suites' fixture run folders (make_run is function-scoped)
    write_run = fixtures.write_run
    root = tmp_path_factory.mktemp("runs")
    for seed, s in enumerate([0.5, 0.7]):
        write_run(root, EASY, "cvm", seed, s, coverage=0.5)
        write_run(root, EASY, "ppo", seed, s / 2, coverage=0.3)
        write_run(root, EASY, "rnd", seed, s / 3, coverage=0.2)
    assert main(["report", str(root)]) == 0
    return root / "report" / "index.html"


def test_report_loads_in_chromium_with_every_image(report_index, tmp_path, capsys):
    # learning curves (success, coverage, log det, drift) and two performance profiles (success, coverage)
    assert len(list((report_index.parent / "plots").glob("*.png"))) == 6
    assert len(list((report_index.parent / "plots").glob("*__profile__*.png"))) == 2
    check_report_files(report_index, {"cvm", "ppo", "rnd"})
    # one launch: every image of the report loads, and a planted missing image is caught (the check can fail)
    dom = check_report_in_browser(report_index, tmp_path, {"cvm", "ppo", "rnd"})
    assert "Exploration coverage" in dom and "Learning curves" in dom and "Performance profiles" in dom
    assert len(re.findall(r"<figure class=.plot.>", dom)) == 4
    assert len(re.findall(r"<figure class=.plot profile.>", dom)) == 2
    assert "aggregate over tasks" in dom and "IQM" in dom


def test_report_file_check_can_fail(report_index, tmp_path):
    report = tmp_path / "report"
    shutil.copytree(report_index.parent, report)
    with pytest.raises(AssertionError):
        check_report_files(report / "index.html", {"cvm", "ppo"})  # a table row more than expected
    next((report / "plots").glob("*drift.png")).unlink()
    with pytest.raises(FileNotFoundError):
        check_report_files(report / "index.html", {"cvm", "ppo", "rnd"})  # a missing image
