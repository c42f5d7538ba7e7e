"""The HTML report in a real headless browser (Debian's chromium), and the plots' arithmetic."""

from __future__ import annotations

import numpy as np
import pytest
from browser import browser_dom, check_report_in_browser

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


def test_report_loads_in_chromium_with_every_image(tmp_path, make_run, capsys):
    for seed, s in enumerate([0.5, 0.7]):
        make_run(tmp_path, EASY, "cvm", seed, s, coverage=0.5)
        make_run(tmp_path, EASY, "ppo", seed, s / 2, coverage=0.3)
        make_run(tmp_path, EASY, "rnd", seed, s / 3, coverage=0.2)
    assert main(["report", str(tmp_path)]) == 0
    assert "4 plots" in capsys.readouterr().out  # success, coverage, log det, drift
    index = tmp_path / "report" / "index.html"
    dom = check_report_in_browser(index, tmp_path, {"cvm", "ppo", "rnd"})
    assert "Exploration coverage" in dom and "Learning curves" in dom
    # the check can fail: a missing image is caught
    next((tmp_path / "report" / "plots").glob("*drift.png")).unlink()
    dom = browser_dom(index, tmp_path)
    assert 'data-images-loaded="3/4"' in dom
