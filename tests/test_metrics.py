"""Episode metrics as data (cvm_bench.metrics): the accumulator's aggregates and the declarations."""

from __future__ import annotations

import sys

import pytest
import torch

from cvm_bench.metrics import SUCCESS_METRICS, EpisodeStats, Metric, as_metrics, declared_metrics

METRICS = (Metric("hit", "any"), Metric("last", "final"), Metric("peak", "max", higher_is_better=False),
           Metric("avg", "mean", key="level"))


def _feed(stats: EpisodeStats, steps: list[tuple[list, list, list, list]]) -> list[dict]:
    """Per step (reward, hit, value, done) of 2 envs (value: the info of last, peak and level) ->
    what ``step`` returned, as lists."""
    out = []
    for reward, hit, value, done in steps:
        info = {"hit": torch.tensor(hit), "last": torch.tensor(value), "peak": torch.tensor(value),
                "level": torch.tensor(value)}
        out.append({k: v.tolist() for k, v in stats.step(torch.tensor(reward), info, torch.tensor(done)).items()})
    return out


def test_each_aggregate_sums_up_its_episodes_and_restarts_the_finished_envs():
    stats = EpisodeStats(METRICS, 2)
    assert stats.names == ("return", "episode_len", "hit", "last", "peak", "avg")
    got = _feed(stats, [
        ([1.0, 0.5], [False, True], [2.0, -1.0], [False, False]),
        ([1.0, 0.5], [True, False], [4.0, -3.0], [True, False]),   # env 0 ends after 2 steps
        ([0.0, 0.5], [False, False], [1.0, -2.0], [True, True]),   # env 0 after 1 step, env 1 after 3
    ])
    assert got[0] == {k: [0.0, 0.0] for k in stats.names}  # nothing ended: zeros
    assert got[1] == {"return": [2.0, 0.0], "episode_len": [2.0, 0.0], "hit": [1.0, 0.0], "last": [4.0, 0.0],
                      "peak": [4.0, 0.0], "avg": [3.0, 0.0]}
    assert got[2] == {"return": [0.0, 1.5], "episode_len": [1.0, 3.0], "hit": [0.0, 1.0], "last": [1.0, -2.0],
                      "peak": [1.0, -1.0], "avg": [1.0, -2.0]}
    assert stats.reported == {"hit", "last", "peak", "avg"}


def test_unreported_metrics_have_no_value_and_state_round_trips():
    stats = EpisodeStats(METRICS, 2)
    assert set(stats.step(torch.ones(2), {}, torch.tensor([True, False]))) == {"return", "episode_len"}
    _feed(stats, [([1.0, 1.0], [True, False], [5.0, 6.0], [False, False])])
    again = EpisodeStats(METRICS, 2)
    again.load_state_dict(stats.state_dict())
    finish = [([0.0, 0.0], [False, False], [1.0, 1.0], [True, True])]
    assert _feed(again, finish) == _feed(stats, finish)
    # a checkpoint written before the metrics were data held {return, length, success_once}
    old = EpisodeStats(SUCCESS_METRICS, 1)
    old.load_state_dict({"return": torch.tensor([2.0]), "length": torch.tensor([3.0]),
                         "success_once": torch.tensor([True])})
    end = old.step(torch.tensor([1.0]), {"success": torch.tensor([False])}, torch.tensor([True]))
    assert {k: v.item() for k, v in end.items()} == {"return": 3.0, "episode_len": 4.0, "success_once": 1.0,
                                                     "success_at_end": 0.0}


def test_the_accumulator_never_reads_its_tensors_back_to_the_host():
    # "meta" tensors have no data: any .item(), bool() or .cpu() inside update/end would raise
    stats = EpisodeStats(METRICS, 4, device="meta")
    info = {"hit": torch.zeros(4, dtype=torch.bool, device="meta"), "last": torch.zeros(4, device="meta"),
            "peak": torch.zeros(4, device="meta"), "level": torch.zeros(4, device="meta")}
    for _ in range(3):
        out = stats.step(torch.zeros(4, device="meta"), info, torch.zeros(4, dtype=torch.bool, device="meta"))
    assert all(v.shape == (4,) and v.device.type == "meta" for v in out.values())


def test_declarations_are_checked_and_plain_data_is_accepted():
    assert declared_metrics(object) == SUCCESS_METRICS  # a class without EPISODE_METRICS: ManiSkill's success

    class Task:
        EPISODE_METRICS = ({"name": "coverage", "aggregate": "final", "doc": "revealed"}, Metric("steps", "max"))

    cov, steps = declared_metrics(Task)
    assert cov == Metric("coverage", "final", True, "revealed") and cov.info_key == "coverage"
    assert as_metrics([m.to_dict() for m in (cov, steps)]) == (cov, steps)  # final.json's list reads back
    for bad, match in [({"name": "x", "aggregate": "sum"}, "aggregate='sum'; valid values: final, max, mean, any"),
                       ({"name": "return", "aggregate": "final"}, "reserved"),
                       ({"name": "x", "aggregate": "final", "bogus": 1}, "bogus"),
                       ("success", "neither a Metric nor a mapping")]:
        with pytest.raises(ValueError, match=match):
            as_metrics([bad], where="Task.EPISODE_METRICS")
    with pytest.raises(ValueError, match=r"Task.EPISODE_METRICS: metric names \['x'\] are declared more than once"):
        as_metrics([Metric("x", "any"), Metric("x", "max")], where="Task.EPISODE_METRICS")


def test_the_metrics_module_imports_no_torch_and_no_maniskill():
    import subprocess

    code = "import sys, cvm_bench.metrics; print(sorted(m for m in ('torch', 'mani_skill', 'sapien') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
