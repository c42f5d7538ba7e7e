"""Episode metrics as data (cvm_bench.metrics): the accumulator's aggregates, the declarations, and a
metric declared by a task alone reaching the evaluator, final.json and the leaderboard."""

from __future__ import annotations

import json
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


# --- a metric declared by a task alone reaches every consumer -------------------------------
TEST_TASK = "CVMTest-PushCubeReach-v1"
REACH = Metric("tcp_to_cube", "mean", higher_is_better=False, doc="mean distance of the gripper to the cube (m)")


@pytest.fixture(scope="module")
def reach_task():
    """PushCube-v1 with one more declared metric, registered in ManiSkill's registry (this test's only code)."""
    from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    if TEST_TASK not in REGISTERED_ENVS:
        @register_env(TEST_TASK, max_episode_steps=10)
        class PushCubeReachEnv(PushCubeEnv):
            EPISODE_METRICS = (*SUCCESS_METRICS, REACH)

            def evaluate(self):
                return {**super().evaluate(),
                        "tcp_to_cube": torch.linalg.norm(self.agent.tcp.pose.p - self.obj.pose.p, dim=1)}

    return TEST_TASK


def test_a_metric_added_to_a_task_reaches_the_logs_final_json_and_the_leaderboard(tmp_path, reach_task):
    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.suites import leaderboard, results
    from cvm_bench.training import train

    cfg = TrainConfig(task=reach_task, num_envs=1, num_steps=10, total_steps=20, num_minibatches=1, update_epochs=1,
                      hidden_dim=8, hidden_layers=1, tensorboard=False, sim_backend="cpu", eval_episodes=2)
    final = train(cfg, tmp_path / "run", progress=False)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(0 < r["train/tcp_to_cube"] < 1 for r in rows)  # one 10-step episode per iteration
    assert 0 < rows[-1]["eval/tcp_to_cube"] < 1 and final["eval/tcp_to_cube"] == rows[-1]["eval/tcp_to_cube"]
    assert final["metrics"][-1] == REACH.to_dict()

    # a second method whose gripper stays closer: it ranks first, the metric being lower-is-better
    other = tmp_path / "other"
    other.mkdir()
    for name in ("config.json", "final.json"):
        data = json.loads((tmp_path / "run" / name).read_text())
        data["method"] = "rnd"
        data["eval/tcp_to_cube"] = final["eval/tcp_to_cube"] / 2
        (other / name).write_text(json.dumps(data))
    tables = leaderboard.build_tables(results.pool(results.load_runs(tmp_path).finished))
    table = next(t for t in tables if t.key.startswith("tcp-to-cube"))
    assert table.title.startswith(REACH.doc) and table.columns == [reach_task, "Average"]
    assert [(r.method, r.rank) for r in table.rows] == [("rnd", 1), ("ppo", 2)]
    assert table.rows[1].cells[0].stat.mean == pytest.approx(final["eval/tcp_to_cube"])
    assert table.rows[0].cells[0].bold and "lower is better" in table.caption
    assert [t.key.split("-")[0] for t in tables if not t.key.startswith("throughput")] == ["success", "aggregate", "tcp"]
