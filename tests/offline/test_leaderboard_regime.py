"""The leaderboard names the offline regime and never pools or ranks online and offline runs together."""

import pytest

from cvm_bench.suites import leaderboard, results
from tests.suites.conftest import write_run


def test_offline_table_is_titled_and_counts_gradient_updates(tmp_path):
    for m, s in (("ppo", 0.5), ("cvm", 0.7)):
        write_run(tmp_path, "CVM-Grasp-v1", m, 0, s, suite="offline-quick", label=m, regime="offline", dataset="auto")
    groups = results.pool(results.load_runs(tmp_path).finished)
    assert {g.regime for g in groups} == {"offline"}
    table = leaderboard.build_tables(groups)[0]
    assert "offline regime" in table.title and "gradient updates per run" in table.caption


def test_online_and_offline_runs_are_not_pooled(tmp_path):
    write_run(tmp_path / "a", "CVM-Grasp-v1", "cvm", 0, 0.5, regime="offline", dataset="auto")
    write_run(tmp_path / "b", "CVM-Grasp-v1", "cvm", 1, 0.1)  # an online run (no regime key: older trainer)
    with pytest.raises(results.PoolingError, match="refusing to pool 2 runs"):
        results.pool(results.load_runs(tmp_path).finished)


def test_online_and_offline_columns_are_not_ranked_together(tmp_path):
    write_run(tmp_path, "CVM-Grasp-v1", "cvm", 0, 0.5, suite="mixed", label="cvm", regime="offline", dataset="auto")
    write_run(tmp_path, "CVM-Handover-v1", "cvm", 0, 0.1, suite="mixed", label="cvm", regime="online")
    with pytest.raises(results.PoolingError, match="online and offline"):
        results.pool(results.load_runs(tmp_path).finished)
