"""collect(): ManiSkill trajectory format, resumability, the card, named errors."""

import json

import h5py
import numpy as np
import pytest
import torch

from cvm_bench.offline import data as offline_data
from cvm_bench.offline.datasets import collect


def test_maniskill_reads_the_grasp_dataset(grasp_dataset):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset
    from mani_skill.utils.io_utils import load_json

    meta = load_json(str(grasp_dataset / "trajectories.json"))
    assert meta["env_info"]["env_id"] == "CVM-Grasp-v1"
    assert meta["env_info"]["env_kwargs"]["control_mode"] == "pd_joint_pos"
    assert len(meta["episodes"]) == 8 and meta["episodes"][3]["episode_seed"] == 3
    ds = ManiSkillTrajectoryDataset(str(grasp_dataset / "trajectories.h5"))
    card = json.loads((grasp_dataset / "card.json").read_text())
    assert len(ds) == card["transitions"] == sum(e["elapsed_steps"] for e in meta["episodes"])
    assert ds.actions.shape == (len(ds), 16) and ds.obs["state"].shape[0] == len(ds)
    with h5py.File(grasp_dataset / "trajectories.h5") as f:
        T = f["traj_0/actions"].shape[0]
        assert f["traj_0/obs/state"].shape[0] == T + 1  # the reset observation first
        for k in ("rewards", "terminated", "truncated", "success"):
            assert f[f"traj_0/{k}"].shape == (T,)
        assert bool(f["traj_0/terminated"][-1] or f["traj_0/truncated"][-1])
    # the solver solves Grasp: the card's success rate is the episodes' own success flags
    assert card["success_rate"] == np.mean([e["success"] for e in meta["episodes"]]) >= 0.9
    assert card["task"] == "CVM-Grasp-v1" and card["seeds"] == [0, 7] and card["size_mb"] > 0
    # the task's declared metrics, summed up per episode by the trainers' accumulator
    assert [e["metrics"]["success_once"] for e in meta["episodes"]] == [float(e["success"]) for e in meta["episodes"]]
    assert card["metrics"]["success_once"] == card["success_rate"] and set(card["metrics"]) == {
        "success_once", "success_at_end"}
    assert "solve_grasp" in card["solver"]


def test_discrete_navigation_dataset(nav_dataset):
    d = offline_data.load(nav_dataset)
    spec = d.spec(1)
    assert d.discrete and spec.num_actions == 7 and spec.domain == "navigation"
    assert d.actions.dtype.is_floating_point is False and int(d.actions.max()) < 7
    assert d.num_transitions == 3 * 40 and bool(d.truncated[d.starts + d.lengths - 1].all())
    # room coverage's metrics: per-step rows in the h5, the episode's final values in the json
    meta = json.loads((nav_dataset / "trajectories.json").read_text())
    card = json.loads((nav_dataset / "card.json").read_text())
    with h5py.File(nav_dataset / "trajectories.h5") as f:
        for i, e in enumerate(meta["episodes"]):
            assert f[f"traj_{i}/revealed_area_m2"].shape == (40,)
            assert e["metrics"]["coverage"] == e["coverage"] == pytest.approx(float(f[f"traj_{i}/coverage"][-1]))
            assert e["metrics"]["revealed_area_m2"] == pytest.approx(float(f[f"traj_{i}/revealed_area_m2"][-1]))
    assert card["metrics"]["coverage"] == pytest.approx(card["coverage"]) and card["metrics"]["revealed_area_m2"] > 0
    # s_{t+1} of a transition is s_t of the next one inside a trajectory
    i = int(d.starts[1]) + 5
    idx = np.array([i])
    assert np.array_equal(d.obs(idx, next_=True)["state"].numpy(), d.obs(idx + 1)["state"].numpy())


def test_resume_continues_and_matches_an_uninterrupted_collection(tmp_path, grasp_dataset):
    out = tmp_path / "g"
    collect("CVM-Grasp-v1", episodes=2, out_dir=out, action_noise=0.01, progress=False)
    first = (out / "shards" / "ep_000001.npz").stat().st_mtime_ns
    card = collect("CVM-Grasp-v1", episodes=3, out_dir=out, action_noise=0.01, progress=False)
    assert card["episodes"] == 3 and (out / "shards" / "ep_000001.npz").stat().st_mtime_ns == first
    ref = tmp_path / "ref"
    collect("CVM-Grasp-v1", episodes=3, out_dir=ref, action_noise=0.01, progress=False)
    with h5py.File(out / "trajectories.h5") as a, h5py.File(ref / "trajectories.h5") as b:
        for k in ("actions", "rewards", "obs/state"):
            assert np.array_equal(a[f"traj_2/{k}"][:], b[f"traj_2/{k}"][:])
    # noise changes the actions (the noiseless fixture has the same seeds)
    with h5py.File(out / "trajectories.h5") as a, h5py.File(grasp_dataset / "trajectories.h5") as c:
        assert not np.array_equal(a["traj_0/actions"][:], c["traj_0/actions"][:])
    with pytest.raises(ValueError, match="other settings.*action_noise"):
        collect("CVM-Grasp-v1", episodes=3, out_dir=out, action_noise=0.0, progress=False)


@pytest.mark.parametrize("kwargs, match", [
    (dict(task="CVM-Nope-v1"), "unknown task 'CVM-Nope-v1'.*CVM-Grasp-v1"),
    (dict(task="PushCube-v1"), "no solver for task 'PushCube-v1'.*CVM-Grasp-v1"),
    (dict(episodes=0), "episodes must be an int >= 1, got 0"),
    (dict(action_noise=2.0), r"action_noise must be a number in \[0, 1\]"),
    (dict(obs_mode="pointcloud"), "obs_mode='pointcloud'; valid values for a dataset on the cpu backend: state"),
])
def test_named_errors(tmp_path, kwargs, match):
    args = {**dict(task="CVM-Grasp-v1", episodes=1, out_dir=tmp_path / "x", progress=False), **kwargs}
    with pytest.raises(ValueError, match=match):
        collect(**args)


def test_unwritable_dir(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(ValueError, match="cannot be created|not a writable directory"):
        collect("CVM-Grasp-v1", episodes=1, out_dir=blocker / "sub", progress=False)


def test_load_names_a_missing_dataset(tmp_path):
    with pytest.raises(ValueError, match="lacks trajectories.h5.*cvm-bench collect"):
        offline_data.load(tmp_path)


REPLAY = """
import glob, os, shutil, sys, tyro, cvm_bench.tasks
cvm_bench.tasks.load_task_modules()
from mani_skill.trajectory import replay_trajectory as r
traj = sys.argv[1]
for i, extra in enumerate(([], ["--use-env-states"])):  # both modes in one process (one ManiSkill import)
    r.main(tyro.cli(r.Args, args=["--traj-path", traj, "-b", "physx_cpu", "-o", "state", "--save-traj",
                                  "--allow-failure", "--count", "1", *extra]))
    for p in glob.glob(os.path.join(os.path.dirname(traj), "trajectories.state.*")):
        shutil.move(p, p.replace("trajectories.state.", f"mode{i}.trajectories.state."))
"""


@pytest.mark.slow  # ManiSkill's replay tool in a subprocess per family (CI: `make test-slow`)
@pytest.mark.parametrize("which", ["grasp_dataset", "nav_dataset"])
def test_maniskills_replay_tool_replays_our_datasets_by_actions_and_by_env_states(which, tmp_path, request):
    """Datasets hold the env states as ManiSkill's RecordEpisode writes them (T + 1 rows of get_state_dict()), so
    ManiSkill's own replay tool (mani_skill.trajectory.replay_trajectory) replays them both ways, on both task
    families, and writes T + 1 observations per demo. (Neither way reproduces the recorded observations exactly:
    by states, each step starts from the recorded state but the controllers' targets are not part of it; see
    docs/protocol.md.)"""
    import os
    import shutil
    import subprocess
    import sys

    src = request.getfixturevalue(which)
    d = tmp_path / "ds"
    shutil.copytree(src, d)
    with h5py.File(d / "trajectories.h5") as f:
        g = f["traj_0"]
        T = g["actions"].shape[0]
        assert set(g["env_states"]) >= {"actors", "articulations"}
        assert all(v.shape[0] == T + 1 for grp in g["env_states"].values() for v in grp.values())
        recorded = g["obs/state"][:]
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    r = subprocess.run([sys.executable, "-c", REPLAY, str(d / "trajectories.h5")], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (r.stdout + r.stderr).count("1/1=100.00% demos saved") == 2
    for mode in (0, 1):  # by actions, by env states
        with h5py.File(next(d.glob(f"mode{mode}.trajectories.state.*.h5"))) as f:
            replayed = f["traj_0/obs"][:]
        assert replayed.shape == recorded.shape  # T + 1 rows, the same state layout
        if mode:  # the first recorded state, set back: the reset observation exactly
            np.testing.assert_allclose(replayed[0], recorded[0], atol=1e-5)


REPLAY_RGB = """
import sys, tyro, cvm_bench.tasks
cvm_bench.tasks.load_task_modules()
from mani_skill.trajectory import replay_trajectory as r
r.main(tyro.cli(r.Args, args=["--traj-path", sys.argv[1], "-b", "physx_cpu", "-o", "rgb", "--save-traj",
                              "--allow-failure", "--count", "1"]))
"""


@pytest.mark.slow  # two collections and ManiSkill's replay tool in a subprocess (CI: `make test-slow`)
def test_collect_in_rgb_gives_the_images_of_maniskills_replay_of_the_state_dataset(tmp_path):
    """The ManiSkill way to image datasets: collect in `state`, replay with `-o rgb`. The demos record the reset
    kwargs their solver used (a reconfiguring reset: the same pepper), so the replay by actions reproduces the
    demo, and its images are `collect --obs-mode rgb`'s pixel for pixel (top camera, 16x16, 1% action noise)."""
    import glob
    import os
    import subprocess
    import sys

    kw = dict(episodes=1, seed=5, action_noise=0.01, progress=False,
              env_kwargs={"control_mode": "pd_joint_pos", "camera_size": 16, "robot_uids": ["panda", "panda"]})
    collect("CVM-Grasp-v1", out_dir=tmp_path / "state", **kw)
    collect("CVM-Grasp-v1", out_dir=tmp_path / "rgb", obs_mode="rgb", **kw)
    meta = json.loads((tmp_path / "state" / "trajectories.json").read_text())
    assert meta["episodes"][0]["reset_kwargs"] == {"seed": 5, "options": {"reconfigure": True}}
    env = {**os.environ, "MS_SKIP_ASSET_DOWNLOAD_PROMPT": "1"}
    r = subprocess.run([sys.executable, "-c", REPLAY_RGB, str(tmp_path / "state" / "trajectories.h5")],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    (replayed,) = glob.glob(str(tmp_path / "state" / "trajectories.rgb.*.h5"))
    with h5py.File(replayed) as a, h5py.File(tmp_path / "rgb" / "trajectories.h5") as b:
        images, collected = a["traj_0/obs/sensor_data/top_camera/rgb"][:], b["traj_0/obs/rgb"][:]
        assert np.array_equal(a["traj_0/actions"][:], b["traj_0/actions"][:])
    assert images.shape == collected.shape == (len(collected), 16, 16, 3) and len(collected) > 10
    assert np.array_equal(images, collected)


def test_only_successes_keeps_the_solved_demos_resumably_and_says_how_many_were_tried(tmp_path):
    """With heavy action noise and a short horizon the explorer fails some demos (the bimanual solvers fail 8-14%
    with 1% noise): only the successes are kept, the card says tried / kept and which seeds failed,
    and a collection stopped half way resumes to the same bytes. The torch simulator: seconds, not minutes."""
    task = "CVM-RoomCoverage-Easy-v1"
    kw = dict(episodes=3, action_noise=0.5, only_successes=True, progress=False,
              env_kwargs={"max_episode_steps": 120, "layout_seed": 0, "sim_backend": "torch"})
    card = collect(task, out_dir=tmp_path / "a", **kw)
    assert card["only_successes"] and card["kept"] == 3 and card["success_rate"] == 1.0
    assert card["tried"] == 3 + len(card["failed_seeds"]) and card["failed_seeds"]  # some failed
    assert sorted(card["seeds"] + card["failed_seeds"]) == list(range(card["tried"]))
    data = offline_data.load(tmp_path / "a")
    assert bool(data.success.reshape(-1).any()) and data.num_trajectories == 3
    # a collection stopped after one kept demo continues with the next untried seed: the same dataset
    part = collect(task, out_dir=tmp_path / "b", **{**kw, "episodes": 1})
    assert part["kept"] == 1
    (tmp_path / "b" / "card.json").unlink()
    again = collect(task, out_dir=tmp_path / "b", **kw)
    assert {k: again[k] for k in ("seeds", "tried", "failed_seeds")} == {k: card[k] for k in ("seeds", "tried",
                                                                                                "failed_seeds")}
    with h5py.File(tmp_path / "a" / "trajectories.h5") as fa, h5py.File(tmp_path / "b" / "trajectories.h5") as fb:
        assert np.array_equal(fa["traj_2/actions"][:], fb["traj_2/actions"][:])
    with pytest.raises(ValueError, match="does not take episode_seeds"):
        collect(task, out_dir=tmp_path / "c", episode_seeds=[1, 2], **{**kw, "episodes": 2})


def test_only_successes_with_no_success_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"only_successes: 0 successful demos of CVM-RoomCoverage-Easy-v1 in 10 tries"):
        collect("CVM-RoomCoverage-Easy-v1", episodes=1, out_dir=tmp_path / "n", only_successes=True, progress=False,
                env_kwargs={"max_episode_steps": 4, "layout_seed": 0, "sim_backend": "torch"})


def test_the_solvers_actions_before_the_noise_are_recorded_beside_the_executed_ones(nav_dataset, grasp_dataset):
    """expert_actions: the solver's commands (DART-style labels); actions: what was executed (what replays). At 10%
    discrete noise about 10% x 6/7 of the executed actions differ from the solver's; without noise none."""
    d = offline_data.load(nav_dataset)
    assert d.expert_actions is not None and d.expert_actions.shape == d.actions.shape
    differ = float((d.expert_actions != d.actions).float().mean())
    assert 0.02 < differ < 0.2
    g = offline_data.load(grasp_dataset)  # collected without noise
    assert torch.equal(g.expert_actions, g.actions)


def test_expert_labels_from_a_dataset_without_them_are_refused_by_name(nav_dataset, tmp_path):
    import shutil

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.offline.train import OfflineTrainer, offline_defaults

    old = tmp_path / "old"
    shutil.copytree(nav_dataset, old)
    with h5py.File(old / "trajectories.h5", "r+") as f:  # as a dataset collected before they were recorded
        for name in f:
            del f[name]["expert_actions"]
    assert offline_data.load(old).expert_actions is None
    cfg = TrainConfig(**{**dict(task="CVM-RoomCoverage-Easy-v1", method="sac+bc", regime="offline", dataset=str(old),
                                total_steps=10, num_steps=10, eval_episodes=0, tensorboard=False),
                         **offline_defaults(old), "offline_kwargs": {"bc_labels": "expert"}})
    with pytest.raises(ValueError, match="bc_labels='expert'.*expert_actions.*collect it again"):
        OfflineTrainer(cfg)
    OfflineTrainer(TrainConfig(**{**cfg.__dict__, "offline_kwargs": {"bc_labels": "expert"}, "dataset": str(nav_dataset)}))


def _versionless_copy(grasp_dataset, tmp_path, field: str):
    """A copy of the Grasp dataset whose card lacks ``field`` (as collected before it existed; the card checked
    to hold 1 first), the card without it and an offline config on the copy."""
    import json
    import shutil

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.offline.train import offline_defaults

    card = json.loads((grasp_dataset / "card.json").read_text())
    assert card[field] == 1
    old = tmp_path / "old"
    shutil.copytree(grasp_dataset, old)
    del card[field]
    (old / "card.json").write_text(json.dumps(card))
    cfg = TrainConfig(**{**dict(task="CVM-Grasp-v1", method="sac+bc", regime="offline", dataset=str(old),
                                total_steps=10, num_steps=10, eval_episodes=0, tensorboard=False),
                         **offline_defaults(old)})
    return old, card, cfg


def test_a_dataset_of_another_scene_version_is_refused_by_name(grasp_dataset, tmp_path, monkeypatch):
    """A task whose scene changed physics raises SCENE_VERSION: its datasets record the version they were played
    in, a run refuses one of another version (naming both), the "auto" cache keeps the new version's demos in their
    own folder, and a card from before versions (no field) reads as version 1; a corrupt field is named."""
    import json

    from cvm_bench.errors import CorruptFileError
    from cvm_bench.offline.datasets import default_dataset_dir
    from cvm_bench.offline.train import OfflineTrainer
    from cvm_bench.tasks import task_facts

    old, card, cfg = _versionless_copy(grasp_dataset, tmp_path, "scene_version")
    OfflineTrainer(cfg)  # version 1 both
    assert not default_dataset_dir("CVM-Grasp-v1").name.endswith("scene1")
    monkeypatch.setattr(task_facts("CVM-Grasp-v1"), "SCENE_VERSION", 2)
    with pytest.raises(ValueError, match="collected on scene version 1 of CVM-Grasp-v1, which is at version 2"):
        OfflineTrainer(cfg)
    assert default_dataset_dir("CVM-Grasp-v1", "state", 0.01).name.endswith("__scene2")
    (old / "card.json").write_text(json.dumps({**card, "scene_version": "2"}))
    with pytest.raises(CorruptFileError, match="scene_version.*'2'.*int >= 1"):
        OfflineTrainer(cfg)


def test_a_new_solver_version_gets_its_own_cache_folder_and_an_old_one_still_loads(grasp_dataset, tmp_path,
                                                                                   monkeypatch):
    """SOLVER_VERSION: a dataset's card records the solver version that played it, the "auto" cache keeps a newer
    version's demos in their own folder (a suite never trains on an older solver's cached demos), a dataset of
    another version still loads (same task, same scene), a card without the field reads as 1, a corrupt one is
    named. The bimanual solvers are at version 2."""
    import json

    from cvm_bench.errors import CorruptFileError
    from cvm_bench.offline.datasets import default_dataset_dir, solver_version
    from cvm_bench.offline.train import OfflineTrainer
    from cvm_bench.tasks import task_facts

    assert solver_version("CVM-Handover-v1") == solver_version("CVM-TargetedHandover-v1") == 2
    assert default_dataset_dir("CVM-Handover-v1", "state", 0.01).name.endswith("__solver2")
    assert default_dataset_dir("CVM-TargetedHandover-v1", "state", 0.01).name.endswith("__scene2__solver2")
    before = default_dataset_dir("CVM-Grasp-v1", "state", 0.01)
    assert "solver" not in before.name
    old, card, cfg = _versionless_copy(grasp_dataset, tmp_path, "solver_version")
    monkeypatch.setattr(task_facts("CVM-Grasp-v1"), "SOLVER_VERSION", 3)
    assert default_dataset_dir("CVM-Grasp-v1", "state", 0.01) == before.with_name(before.name + "__solver3")
    OfflineTrainer(cfg)  # version 1's demos load under version 3
    (old / "card.json").write_text(json.dumps({**card, "solver_version": 0}))
    with pytest.raises(CorruptFileError, match="solver_version.*0.*int >= 1"):
        OfflineTrainer(cfg)


def test_a_dataset_whose_shapes_the_evaluation_env_does_not_give_is_refused_before_training(grasp_dataset):
    """A dataset collected before a task's observations changed (TargetedHandover's state: 137 -> 144-d) is refused
    before any update, naming both shapes (the run loop calls check_eval_env with the evaluation envs' spec), not
    by a shape error at the first evaluation."""
    import dataclasses

    from cvm_bench.agents.config import TrainConfig
    from cvm_bench.offline.train import OfflineTrainer, offline_defaults

    cfg = TrainConfig(**{**dict(task="CVM-Grasp-v1", method="sac+bc", regime="offline", dataset=str(grasp_dataset),
                                total_steps=10, num_steps=10, eval_episodes=0, tensorboard=False),
                         **offline_defaults(grasp_dataset)})
    trainer = OfflineTrainer(cfg)
    spec = trainer.data.spec(1)
    trainer.check_eval_env(spec)  # the dataset's own shapes: fine
    (dim,) = spec.obs_shapes["state"]
    wider = dataclasses.replace(spec, obs_shapes={"state": (dim + 7,)})
    with pytest.raises(ValueError, match=rf"holds observations \{{'state': \({dim},\)\}}.*gives observations "
                                         rf"\{{'state': \({dim + 7},\)\}}.*collect the dataset again"):
        trainer.check_eval_env(wider)
    with pytest.raises(ValueError, match="actions"):
        trainer.check_eval_env(dataclasses.replace(spec, action_shape=(3,)))
